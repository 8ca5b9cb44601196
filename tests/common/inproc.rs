//! The router in-process over a real job service, with a scriptable fake runner in place of the engine.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::http::{HeaderMap, Method, Request, StatusCode};
use axum::Router;
use http_body_util::BodyExt;
use material_transfer::api::{self, Access, AppState, Limits};
use material_transfer::job::{
    Defaults, JobContext, JobControl, JobRunner, Phase, Progress, ResultFile, RunError, RunOutcome,
    RunnerFactory,
};
use material_transfer::material::DecodeLimits;
use material_transfer::service::{Backend, JobService, ServiceConfig};
use serde_json::{json, Value};
use tower::ServiceExt;

/// The manifest `defaults` of the brief (real bundles have the same shape), with short stages.
pub fn manifest() -> Value {
    json!({
        "name": "fake", "description": "in-process test bundle", "format_version": 1,
        "resolution": 32, "refine_resolution": 64,
        "graphs": {"generator": {"kind": "forward", "purpose": "latent -> maps", "resolution": 32}},
        "weights": {"file": "weights.bin", "bytes": 0, "sha256": "0", "provenance": {"generator": "random init (test)"}},
        "defaults": {
            "projection": {"iterations": 3, "lr": 0.08, "normal_weight_start": 10.0, "normal_weight_end": 1.0, "early_stop_loss": 0.02, "vgg_weight": 0.001, "render_weight": 1.0},
            "transfer": {"iterations": 4, "lr": 0.02, "betas": [0.9, 0.999]},
            "pixel": {"iterations": 4, "lr": 0.01}, "refine": {"iterations": 2, "lr": 0.005, "resolution": 64},
            "weights": {"style": 1.0, "content": 1.0, "style_layers": [5, 5, 5, 0.5, 5, 5, 5, 5], "normal_smoothness": 0.1, "reference": 0.1},
            "light": "point", "loss": "wasserstein", "prior": "gan", "preview_every": 2, "max_rules": 4,
            "light_presets": {
                "point": {"kind": "point", "position": [0, 0, 25], "camera": [0, 0, 25], "power": [3300, 3300, 3300], "size": 30},
                "dir": {"kind": "dir", "position": [0, 0, 1], "camera": [0, 0, 2], "power": [3.0, 3.0, 3.0], "size": 1}
            }
        }
    })
}

/// A door the fake runner waits at between iterations while it is closed.
#[derive(Default)]
pub struct Gate {
    closed: Mutex<bool>,
    cv: Condvar,
}

impl Gate {
    pub fn close(&self) {
        *self.closed.lock().unwrap() = true;
    }
    pub fn is_closed(&self) -> bool {
        *self.closed.lock().unwrap()
    }
    pub fn open(&self) {
        *self.closed.lock().unwrap() = false;
        self.cv.notify_all();
    }
    /// Wait while closed, but give up when `stop()` says so (cancel), checking every 10 ms.
    fn pass(&self, stop: impl Fn() -> bool) -> bool {
        let mut g = self.closed.lock().unwrap();
        while *g {
            if stop() {
                return false;
            }
            g = self
                .cv
                .wait_timeout(g, Duration::from_millis(10))
                .unwrap()
                .0;
        }
        true
    }
}

/// What the fake runner does and what it saw.
#[derive(Default)]
pub struct Script {
    pub gate: Gate,
    /// Sleep per iteration.
    pub step: Mutex<Duration>,
    /// Return an error instead of finishing.
    pub fail: Mutex<bool>,
    /// Panic in the middle of the job.
    pub panic: Mutex<bool>,
    /// Keep running through a closed gate's cancel (a runner slow to notice).
    pub ignore_cancel: Mutex<bool>,
    /// Fail the factory (the runner cannot be built).
    pub factory_error: Mutex<Option<String>>,
    pub runs: AtomicU32,
    pub cancels_seen: AtomicU32,
    pub factory_calls: AtomicU32,
    /// Iteration each run resumed from (0 = fresh).
    pub resumed_from: Mutex<Vec<u32>>,
}

pub struct FakeRunner {
    script: Arc<Script>,
}

pub fn fake_factory(script: Arc<Script>) -> RunnerFactory {
    Arc::new(move || {
        script.factory_calls.fetch_add(1, Ordering::SeqCst);
        if let Some(e) = script.factory_error.lock().unwrap().clone() {
            anyhow::bail!("{e}");
        }
        Ok(Box::new(FakeRunner {
            script: script.clone(),
        }) as Box<dyn JobRunner>)
    })
}

impl JobRunner for FakeRunner {
    /// Every failure of the fake is an engine fault.
    fn run(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> Result<RunOutcome, RunError> {
        self.count(ctx, ctl).map_err(RunError::Engine)
    }
}

impl FakeRunner {
    /// Counts iterations over projection then transfer, writing the count as its checkpoint so a
    /// resumed run continues where it stopped; writes a preview every `preview_every`, then a
    /// map and a report.
    fn count(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> anyhow::Result<RunOutcome> {
        let s = &self.script;
        s.runs.fetch_add(1, Ordering::SeqCst);
        anyhow::ensure!(
            ctx.input_dir.join("target0").is_file(),
            "no target0 in the inputs"
        );
        let start: u32 = std::fs::read_to_string(&ctx.checkpoint_path)
            .ok()
            .and_then(|t| t.trim().parse().ok())
            .unwrap_or(0);
        s.resumed_from.lock().unwrap().push(start);
        let stages = [
            (Phase::Projection, ctx.spec.projection.iterations),
            (Phase::Transfer, ctx.spec.transfer.iterations),
        ];
        let mut done = 0u32;
        for (phase, n) in stages {
            for i in 1..=n {
                done += 1;
                if done <= start {
                    continue;
                }
                if ctl.is_canceled() && !*s.ignore_cancel.lock().unwrap() {
                    s.cancels_seen.fetch_add(1, Ordering::SeqCst);
                    return Ok(RunOutcome::Canceled);
                }
                let step = *s.step.lock().unwrap();
                if !step.is_zero() {
                    std::thread::sleep(step);
                }
                if *s.panic.lock().unwrap() && phase == Phase::Transfer {
                    panic!("fake runner panics as asked");
                }
                let losses: BTreeMap<String, f32> = [
                    ("loss".to_string(), 1.0 / done as f32),
                    ("style".to_string(), 0.5),
                ]
                .into();
                ctl.progress(&Progress {
                    phase,
                    iteration: i,
                    total: n,
                    losses,
                });
                // File writes are slow on some disks (milliseconds): checkpoint only before
                // waiting at a closed gate and every 50 iterations.
                if s.gate.is_closed() || done.is_multiple_of(50) {
                    std::fs::write(&ctx.checkpoint_path, done.to_string())?;
                }
                if phase == Phase::Transfer
                    && ctx.spec.preview_every > 0
                    && i % ctx.spec.preview_every == 0
                {
                    let name = format!("previews/transfer_{i:04}.png");
                    std::fs::create_dir_all(ctx.output_dir.join("previews"))?;
                    std::fs::write(ctx.output_dir.join(&name), super::fixtures::png_rgb(4, 4))?;
                    ctl.preview_ready(&name);
                }
                // A closed gate holds the job after this iteration (progress and checkpoint
                // written), until it is opened or the job is canceled.
                if !s
                    .gate
                    .pass(|| ctl.is_canceled() && !*s.ignore_cancel.lock().unwrap())
                {
                    s.cancels_seen.fetch_add(1, Ordering::SeqCst);
                    return Ok(RunOutcome::Canceled);
                }
            }
        }
        if *s.fail.lock().unwrap() {
            // Engine errors name files by their server paths, as real ones do.
            anyhow::bail!(
                "fake runner fails as asked (reading {})",
                ctx.input_dir.join("target0").display()
            );
        }
        ctl.progress(&Progress {
            phase: Phase::Writing,
            iteration: 0,
            total: 1,
            losses: BTreeMap::new(),
        });
        std::fs::write(
            ctx.output_dir.join("albedo.png"),
            super::fixtures::png_rgb(8, 8),
        )?;
        std::fs::write(ctx.output_dir.join("report.json"), br#"{"ok": true}"#)?;
        Ok(RunOutcome::Completed {
            files: vec![
                ResultFile {
                    name: "albedo.png".into(),
                    media_type: "image/png".into(),
                    kind: "map".into(),
                },
                ResultFile {
                    name: "report.json".into(),
                    media_type: "application/json".into(),
                    kind: "report".into(),
                },
            ],
            summary: json!({"resumed_from": start, "iterations": done}),
        })
    }
}

pub struct Options {
    pub workers: usize,
    pub queue_capacity: usize,
    pub max_upload_bytes: u64,
    pub decode: DecodeLimits,
    pub max_decoded_bytes: u64,
    pub max_buffered_upload_bytes: u64,
    pub upload_wait: Duration,
    pub job_ttl: Option<Duration>,
    pub access: Access,
    pub webhooks: material_transfer::service::webhook::WebhookConfig,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            workers: 1,
            queue_capacity: 16,
            max_upload_bytes: 8 * 1024 * 1024,
            decode: DecodeLimits {
                max_pixels: 4096 * 4096,
                max_dimension: 8192,
                working_side: None,
            },
            max_decoded_bytes: 1 << 30,
            max_buffered_upload_bytes: 64 * 1024 * 1024,
            upload_wait: Duration::from_secs(30),
            job_ttl: None,
            access: Access::default(),
            webhooks: Default::default(),
        }
    }
}

/// A router over a real `JobService` in a temporary data dir, running the fake runner.
pub struct TestApp {
    pub router: Router,
    pub service: Arc<JobService>,
    pub script: Arc<Script>,
    pub dir: tempfile::TempDir,
}

impl TestApp {
    pub fn new(opts: Options) -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        TestApp::in_dir(dir, opts, Arc::new(Script::default()))
    }

    /// Start (again) on an existing data dir: the restart of a server.
    pub fn in_dir(dir: tempfile::TempDir, opts: Options, script: Arc<Script>) -> TestApp {
        let service = JobService::start(
            config(dir.path(), &opts),
            Backend::embedded(dir.path(), opts.queue_capacity).unwrap(),
            fake_factory(script.clone()),
        )
        .unwrap();
        let defaults = Defaults::from_manifest(&manifest()).unwrap();
        let limits = Limits {
            max_upload_bytes: opts.max_upload_bytes,
            decode: opts.decode,
            max_decoded_bytes: opts.max_decoded_bytes,
            max_buffered_upload_bytes: opts.max_buffered_upload_bytes,
            upload_wait: opts.upload_wait,
        };
        let state = AppState::new(service.clone(), manifest(), defaults, limits)
            .with_keep_alive(Duration::from_secs(1))
            .with_access(opts.access.clone());
        TestApp {
            router: api::router(state),
            service,
            script,
            dir,
        }
    }

    /// Shut the service down gracefully (asserting that it stopped in time) and hand back its
    /// data folder, for a restart on it.
    pub async fn stop(self) -> tempfile::TempDir {
        let svc = self.service.clone();
        assert!(
            tokio::task::spawn_blocking(move || svc.shutdown(Duration::from_secs(10)))
                .await
                .unwrap()
        );
        self.dir
    }

    pub async fn send(&self, req: Request<Body>) -> Reply {
        let resp = self.router.clone().oneshot(req).await.unwrap();
        let status = resp.status();
        let headers = resp.headers().clone();
        let body = resp.into_body().collect().await.unwrap().to_bytes();
        Reply {
            status,
            headers,
            body,
        }
    }

    pub async fn get(&self, path: &str) -> Reply {
        self.send(Request::get(path).body(Body::empty()).unwrap())
            .await
    }

    pub async fn request(&self, method: Method, path: &str) -> Reply {
        self.send(
            Request::builder()
                .method(method)
                .uri(path)
                .body(Body::empty())
                .unwrap(),
        )
        .await
    }

    /// POST /jobs with a multipart form (with Content-Length, as curl sends it).
    pub async fn submit(&self, form: super::fixtures::Form) -> Reply {
        let (ct, body) = form.finish();
        self.post_body(&ct, body, true).await
    }

    pub async fn post_body(
        &self,
        content_type: &str,
        body: Vec<u8>,
        content_length: bool,
    ) -> Reply {
        let mut req = Request::post("/jobs").header("content-type", content_type);
        if content_length {
            req = req.header("content-length", body.len());
        }
        self.send(req.body(Body::from(body)).unwrap()).await
    }

    /// Submit a minimal valid job; returns its id.
    pub async fn submit_ok(&self, spec: &str) -> String {
        let r = self.submit(super::fixtures::simple_form(spec)).await;
        assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
        r.json()["id"].as_str().unwrap().to_string()
    }

    /// Poll GET /jobs/{id} until `done(job)`; panics after 20 s.
    pub async fn wait_for(&self, id: &str, done: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let job = self.get(&format!("/jobs/{id}")).await.json();
            if done(&job) {
                return job;
            }
            assert!(
                Instant::now() < deadline,
                "timed out waiting for job {id}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    pub async fn wait_state(&self, id: &str, state: &str) -> Value {
        self.wait_for(id, |j| j["state"] == state).await
    }
}

pub fn config(dir: &Path, opts: &Options) -> ServiceConfig {
    ServiceConfig {
        data_dir: dir.to_path_buf(),
        workers: opts.workers,
        queue_capacity: opts.queue_capacity,
        job_ttl: opts.job_ttl,
        retry_after_secs: 7,
        stop_wait: Duration::from_millis(200),
        webhooks: opts.webhooks.clone(),
    }
}

pub struct Reply {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Bytes,
}

impl Reply {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}), status {}: {}", self.status, self.text()))
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).to_string()
    }

    /// Assert an error reply: status, code, and (if given) the field it names.
    pub fn expect_error(&self, status: u16, code: &str, field: Option<&str>) -> Value {
        let v = self.json();
        assert_eq!(self.status.as_u16(), status, "{v}");
        assert_eq!(v["code"], code, "{v}");
        assert!(v["message"].as_str().is_some_and(|m| !m.is_empty()), "{v}");
        if let Some(f) = field {
            assert_eq!(v["field"], f, "{v}");
            assert!(
                v["message"].as_str().unwrap().contains(f),
                "the message should name {f}: {v}"
            );
        }
        v
    }
}

/// Parse an SSE body into (id, event, data JSON) frames.
pub fn parse_sse(text: &str) -> Vec<(i64, String, Value)> {
    let mut out = Vec::new();
    for frame in text.split("\n\n") {
        let (mut id, mut event, mut data) = (None, String::new(), String::new());
        for line in frame.lines() {
            if let Some(v) = line.strip_prefix("id:") {
                id = v.trim().parse().ok();
            } else if let Some(v) = line.strip_prefix("event:") {
                event = v.trim().to_string();
            } else if let Some(v) = line.strip_prefix("data:") {
                data.push_str(v.trim_start());
            }
        }
        if let Some(id) = id {
            out.push((
                id,
                event,
                serde_json::from_str(&data).unwrap_or(Value::Null),
            ));
        }
    }
    out
}
