//! The command line and environment options of `serve` and `run` (`clap` derive with `MT_...`
//! variables).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;

use crate::job::resolution;
use crate::material::DecodeLimits;
use crate::runtime::{Device, SessionTuning};

/// Options shared by `serve` and `run`.
#[derive(Debug, Clone, Args)]
pub struct EngineArgs {
    /// Model bundle directory (holds manifest.json).
    #[arg(long, env = "MT_BUNDLE", default_value = "models/bundles/default")]
    pub bundle: PathBuf,
    /// ONNX Runtime intra-op threads per worker (0 = the CPU cores shared among workers).
    #[arg(long, env = "MT_INTRA_THREADS", default_value_t = 0)]
    pub intra_threads: usize,
    /// Largest width x height accepted for any uploaded image (decompression-bomb guard; 16 Mi
    /// pixels is a 4096 px map or a 12 MP photo).
    #[arg(long, env = "MT_MAX_IMAGE_PIXELS", default_value_t = DecodeLimits::default().max_pixels)]
    pub max_image_pixels: u64,
    /// Largest width or height accepted for any uploaded image.
    #[arg(long, env = "MT_MAX_IMAGE_DIMENSION", default_value_t = DecodeLimits::default().max_dimension)]
    pub max_image_dimension: u32,
    /// Largest side a job returns its maps at: maps are returned at their own size up to this,
    /// larger ones at this size (at most 4096).
    #[arg(long, env = "MT_MAX_OUTPUT_RESOLUTION", default_value_t = resolution::DEFAULT_MAX_OUTPUT,
          value_parser = clap::value_parser!(u32).range(resolution::MIN_OUTPUT as i64..=resolution::MAX_OUTPUT_LIMIT as i64))]
    pub max_output_resolution: u32,
    /// Write a preview every N iterations unless a job's spec says otherwise (default: the bundle's).
    #[arg(long, env = "MT_PREVIEW_EVERY")]
    pub preview_every: Option<u32>,
    /// Where the graphs run: cpu, or cuda[:N] (a build with `--features cuda` and an ONNX Runtime
    /// with the CUDA execution provider, e.g. onnxruntime-gpu's library via ORT_DYLIB_PATH).
    #[arg(long, env = "MT_DEVICE", default_value = "cpu")]
    pub device: Device,
    /// Let idle ONNX Runtime threads spin (faster on a dedicated host, slower on a shared one).
    #[arg(long, env = "MT_INTRA_SPINNING", default_value_t = true, action = clap::ArgAction::Set)]
    pub intra_spinning: bool,
    /// Log lines on stderr: `text` for people, `json` (one object a line, with the job's span)
    /// for log collectors. RUST_LOG sets the levels.
    #[arg(long, env = "MT_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

impl EngineArgs {
    pub fn decode_limits(&self) -> DecodeLimits {
        DecodeLimits {
            max_pixels: self.max_image_pixels,
            max_dimension: self.max_image_dimension,
            working_side: None,
        }
    }

    /// `decode_limits`, with inputs kept at the largest resolution the bundle of `manifest`
    /// works at (its generator's or its largest refinement's), no larger.
    pub fn decode_limits_for(&self, manifest: &serde_json::Value) -> DecodeLimits {
        let mut limits = self.decode_limits();
        let refine_sides = manifest
            .get("refine_resolutions")
            .and_then(|v| v.as_array())
            .into_iter()
            .flatten()
            .filter_map(|v| v.as_u64());
        limits.working_side = ["resolution", "refine_resolution"]
            .iter()
            .filter_map(|k| manifest.get(*k).and_then(|v| v.as_u64()))
            .chain(refine_sides)
            .max()
            .map(|r| r as u32);
        limits
    }

    /// ORT session settings for one of `workers` workers.
    pub fn tuning(&self, workers: usize) -> SessionTuning {
        SessionTuning {
            device: self.device,
            spinning: self.intra_spinning,
            ..SessionTuning::new(self.threads_per_worker(workers))
        }
    }

    /// Intra-op threads for one of `workers` workers.
    pub fn threads_per_worker(&self, workers: usize) -> usize {
        if self.intra_threads > 0 {
            return self.intra_threads;
        }
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        (cores / workers.max(1)).max(1)
    }
}

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub engine: EngineArgs,
    /// Where jobs, their inputs, outputs and checkpoints are kept. With `--store postgres://...`
    /// it holds this replica's cache of the jobs it runs (`cache/<replica>`) and, unless
    /// `--files` says otherwise, the job files of all replicas (`files/`).
    #[arg(long, env = "MT_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// Where jobs, events and the queue are kept: `sqlite` (the embedded default, a database in
    /// the data folder, one server) or `postgres://user:password@host:port/db`, shared by any
    /// number of replicas.
    #[arg(
        long,
        env = "MT_STORE",
        default_value = "sqlite",
        hide_env_values = true
    )]
    pub store: String,
    /// A file holding the `--store` value (a Docker or Kubernetes secret), so that the
    /// database password is on no command line and in no environment.
    #[arg(long, env = "MT_STORE_FILE", conflicts_with = "store")]
    pub store_file: Option<PathBuf>,
    /// With the PostgreSQL store: where job files go, shared by every replica: a folder
    /// (default `<data-dir>/files`; on several hosts a shared mount) or an object store URL
    /// (`s3://bucket/prefix`, `gs://...`, `az://...`, credentials from the usual environment
    /// variables; a build with `--features cloud`).
    #[arg(long, env = "MT_FILES")]
    pub files: Option<String>,
    /// With the PostgreSQL store: this replica's name, unique among the replicas (default: the
    /// host name and a random suffix). A replica restarted with its name takes its
    /// interrupted jobs back at once instead of after their lease. Ignored by `sqlite`.
    #[arg(long, env = "MT_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// With the PostgreSQL store: seconds a running job stays with its replica without a
    /// heartbeat (renewed every third of it); then another replica takes it over and resumes
    /// it from its last checkpoint.
    #[arg(long, env = "MT_LEASE_SECS", default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub lease_secs: u64,
    /// Address to listen on; port 0 picks a free port (the chosen one is printed).
    #[arg(long, env = "MT_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Worker threads, each running one job at a time with its own ONNX Runtime sessions.
    #[arg(long, env = "MT_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Jobs that may wait for a worker; further submissions get 429 with Retry-After.
    #[arg(long, env = "MT_QUEUE_CAPACITY", default_value_t = 16)]
    pub queue_capacity: usize,
    /// Largest `POST /jobs` body, all uploads together (axum's 2 MB default is far too small).
    #[arg(long, env = "MT_MAX_UPLOAD_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_upload_bytes: u64,
    /// Finished jobs are deleted this many seconds after they finished (0 = keep forever).
    #[arg(long, env = "MT_JOB_TTL_SECS", default_value_t = 7 * 24 * 3600)]
    pub job_ttl_secs: u64,
    /// How often expired jobs are looked for.
    #[arg(long, env = "MT_SWEEP_INTERVAL_SECS", default_value_t = 300)]
    pub sweep_interval_secs: u64,
    /// Retry-After sent with 429 when the queue is full.
    #[arg(long, env = "MT_RETRY_AFTER_SECS", default_value_t = 30)]
    pub retry_after_secs: u64,
    /// On SIGTERM/ctrl-c, how long running jobs get to checkpoint and stop.
    #[arg(long, env = "MT_SHUTDOWN_GRACE_SECS", default_value_t = 30)]
    pub shutdown_grace_secs: u64,
    /// Keep-alive comment interval of event streams.
    #[arg(long, env = "MT_SSE_KEEP_ALIVE_SECS", default_value_t = 15)]
    pub sse_keep_alive_secs: u64,
    /// Decoded pixel bytes of all images of one submission together (a budget for the work a
    /// request may cause; each image alone is bounded by --max-image-pixels).
    #[arg(long, env = "MT_MAX_DECODED_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub max_decoded_bytes: u64,
    /// Upload bytes all submissions together hold in memory at once (raised to
    /// --max-upload-bytes if lower). A submission waits up to --upload-wait-secs for its share
    /// (its Content-Length), then gets 503 `uploads_busy` with Retry-After.
    #[arg(long, env = "MT_MAX_BUFFERED_UPLOAD_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub max_buffered_upload_bytes: u64,
    /// How long a submission waits for its share of --max-buffered-upload-bytes.
    #[arg(long, env = "MT_UPLOAD_WAIT_SECS", default_value_t = 30)]
    pub upload_wait_secs: u64,
    /// Seconds a client has to send a request's headers (0 = no limit).
    #[arg(long, env = "MT_HEADER_READ_TIMEOUT_SECS", default_value_t = 10)]
    pub header_read_timeout_secs: u64,
    /// Seconds an idle keep-alive connection stays open (0 = no limit).
    #[arg(long, env = "MT_IDLE_TIMEOUT_SECS", default_value_t = 60)]
    pub idle_timeout_secs: u64,
    /// Slowest accepted request body in bytes per second, after --body-grace-secs (0 = no limit).
    #[arg(long, env = "MT_MIN_BODY_RATE", default_value_t = 1024)]
    pub min_body_rate: u64,
    /// Seconds every request body gets before --min-body-rate applies.
    #[arg(long, env = "MT_BODY_GRACE_SECS", default_value_t = 10)]
    pub body_grace_secs: u64,
    /// Open connections at most; further ones get 503 `too_many_connections` (0 = no limit).
    #[arg(long, env = "MT_MAX_CONNECTIONS", default_value_t = 256)]
    pub max_connections: usize,
    /// How often the data folder and database are checked to still be the ones opened at start.
    #[arg(long, env = "MT_STORAGE_CHECK_SECS", default_value_t = 5)]
    pub storage_check_secs: u64,
    /// API key file: one `<name> <sha256 of the key, hex> [admin]` per line. With it, every route
    /// but /health, /ready, /metrics and /openapi.json needs `Authorization: Bearer <key>`, and a key sees only its own jobs (admin
    /// keys see all).
    #[arg(long, env = "MT_API_KEYS")]
    pub api_keys: Option<PathBuf>,
    /// Browser origins allowed to call the API (comma-separated, `*` for any); they get CORS
    /// headers. Requests with any other foreign `Origin` are refused.
    #[arg(long, env = "MT_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Vec<String>,
    /// Host names requests may address (comma-separated). Default: localhost, 127.0.0.1 and
    /// [::1] when bound to loopback (against DNS rebinding), any otherwise.
    #[arg(long, env = "MT_ALLOWED_HOSTS", value_delimiter = ',')]
    pub allowed_hosts: Vec<String>,
    /// Secret that signs webhook deliveries (`whsec_<base64 of 24 or more random bytes>`, the
    /// Standard Webhooks form). Without it, jobs with a `webhook` are refused.
    #[arg(long, env = "MT_WEBHOOK_SECRET", hide_env_values = true)]
    pub webhook_secret: Option<String>,
    /// A file holding the webhook secret (a Docker or Kubernetes secret), so that it is on no
    /// command line and in no environment.
    #[arg(
        long,
        env = "MT_WEBHOOK_SECRET_FILE",
        conflicts_with = "webhook_secret"
    )]
    pub webhook_secret_file: Option<PathBuf>,
    /// Host names or IP literals webhooks may target (comma-separated), whatever their
    /// addresses. Default: any host whose every address is public (loopback, private,
    /// link-local and unspecified addresses refused).
    #[arg(long, env = "MT_WEBHOOK_ALLOWED_HOSTS", value_delimiter = ',')]
    pub webhook_allowed_hosts: Vec<String>,
    /// Attempts per webhook event, the first included. With the default backoff, 9 attempts
    /// span about 8.5 minutes (pauses of 2, 4, ..., 256 s). Deliveries wait in the job store, so
    /// they go on after a restart or on another replica.
    #[arg(long, env = "MT_WEBHOOK_ATTEMPTS", default_value_t = 9, value_parser = clap::value_parser!(u32).range(1..=20))]
    pub webhook_attempts: u32,
    /// Milliseconds before the second attempt; doubled before each further one, up to 10 minutes.
    #[arg(long, env = "MT_WEBHOOK_BACKOFF_MS", default_value_t = 2000)]
    pub webhook_backoff_ms: u64,
    /// Seconds one webhook attempt may take (connect and answer).
    #[arg(long, env = "MT_WEBHOOK_TIMEOUT_SECS", default_value_t = 10)]
    pub webhook_timeout_secs: u64,
}

impl ServeArgs {
    /// The shared store's settings, or `None` for the embedded one.
    pub fn cluster(&self) -> anyhow::Result<Option<crate::service::ClusterConfig>> {
        use anyhow::Context;
        let (text, flag) = match &self.store_file {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading --store-file {}", path.display()))?;
                let flag = format!("--store-file {}", path.display());
                anyhow::ensure!(!text.trim().is_empty(), "{flag} is empty");
                (text, flag)
            }
            None => (self.store.clone(), "--store".to_string()),
        };
        let store = text.trim();
        if store == "sqlite" {
            // A replica name means nothing to one server (deployments set it for every pod),
            // but files sent elsewhere than the data folder would be a surprise.
            if self.files.is_some() {
                anyhow::bail!("--files needs the shared store (--store postgres://...)");
            }
            return Ok(None);
        }
        // The value is not quoted back: it may hold a password.
        if !(store.starts_with("postgres://") || store.starts_with("postgresql://")) {
            anyhow::bail!("{flag} takes `sqlite` or a `postgres://user:password@host:port/db` URL");
        }
        let files = match &self.files {
            Some(f) => f.clone(),
            None => self.data_dir.join("files").display().to_string(),
        };
        let replica = match &self.replica_id {
            Some(r) if !r.trim().is_empty() => r.trim().to_string(),
            Some(_) => anyhow::bail!("--replica-id must not be empty"),
            None => default_replica_id(),
        };
        Ok(Some(crate::service::ClusterConfig {
            database_url: store.to_string(),
            files,
            replica,
            lease: Duration::from_secs(self.lease_secs),
        }))
    }

    pub fn webhooks(&self) -> anyhow::Result<crate::service::webhook::WebhookConfig> {
        use anyhow::Context;
        let secret = match (&self.webhook_secret, &self.webhook_secret_file) {
            (Some(s), _) => {
                Some(crate::service::webhook::Secret::parse(s).context("--webhook-secret")?)
            }
            (None, Some(path)) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading --webhook-secret-file {}", path.display()))?;
                Some(
                    crate::service::webhook::Secret::parse(&text)
                        .with_context(|| format!("in --webhook-secret-file {}", path.display()))?,
                )
            }
            (None, None) => None,
        };
        Ok(crate::service::webhook::WebhookConfig {
            secret,
            allowed_hosts: self
                .webhook_allowed_hosts
                .iter()
                .map(|h| h.trim().to_string())
                .filter(|h| !h.is_empty())
                .collect(),
            max_attempts: self.webhook_attempts,
            backoff: Duration::from_millis(self.webhook_backoff_ms),
            timeout: Duration::from_secs(self.webhook_timeout_secs.max(1)),
        })
    }

    pub fn job_ttl(&self) -> Option<Duration> {
        (self.job_ttl_secs > 0).then(|| Duration::from_secs(self.job_ttl_secs))
    }

    pub fn conn_limits(&self) -> crate::api::ConnLimits {
        crate::api::ConnLimits {
            header_read_timeout: Duration::from_secs(self.header_read_timeout_secs),
            idle_timeout: Duration::from_secs(self.idle_timeout_secs),
            min_body_rate: self.min_body_rate,
            body_grace: Duration::from_secs(self.body_grace_secs),
            max_connections: self.max_connections,
        }
    }

    /// Host names to accept: the flag's, else the loopback names for a loopback bind.
    pub fn allowed_hosts(&self) -> Option<Vec<String>> {
        if !self.allowed_hosts.is_empty() {
            Some(
                self.allowed_hosts
                    .iter()
                    .map(|h| h.trim().to_string())
                    .collect(),
            )
        } else if self.bind.ip().is_loopback() {
            Some(crate::api::Access::loopback_hosts())
        } else {
            None
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub engine: EngineArgs,
    /// Folder with the material: albedo, normal, roughness, specular (any supported extension),
    /// and optionally target*.{jpg,png}, mat_mask.png, target_mask*.png and config.json (the
    /// research layout works as it is).
    #[arg(long)]
    pub material: PathBuf,
    /// Target photo(s), in order (target0, target1, ...). Default: the folder's target* files.
    #[arg(long, num_args = 1..)]
    pub target: Vec<PathBuf>,
    /// Job spec: a JSON object (the `spec` part of POST /jobs), or the path of a file holding one.
    #[arg(long)]
    pub spec: Option<String>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

/// The host name and a random suffix: unique per process, readable in logs.
fn default_replica_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "replica".into());
    let suffix = uuid::Uuid::new_v4().simple().to_string();
    format!("{host}-{}", &suffix[..6])
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use crate::cli::{Cli, Command};

    fn serve(args: &[&str]) -> super::ServeArgs {
        let argv = ["material-transfer", "serve"].iter().chain(args);
        match Cli::try_parse_from(argv).unwrap().command {
            Command::Serve(a) => a,
            Command::Run(_) => unreachable!(),
        }
    }

    #[test]
    fn the_webhook_secret_can_come_from_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("secret");
        std::fs::write(&path, "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw\n").unwrap();
        let file = serve(&["--webhook-secret-file", path.to_str().unwrap()]);
        let inline = serve(&["--webhook-secret", "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"]);
        let sign =
            |a: &super::ServeArgs| a.webhooks().unwrap().secret.unwrap().sign("id", 1, b"{}");
        assert_eq!(sign(&file), sign(&inline));
        std::fs::write(&path, "not a secret").unwrap();
        let err = format!("{:#}", file.webhooks().unwrap_err());
        assert!(err.contains("--webhook-secret-file"), "{err}");
        let both = [
            "material-transfer",
            "serve",
            "--webhook-secret",
            "whsec_x",
            "--webhook-secret-file",
            "f",
        ];
        assert!(Cli::try_parse_from(both).is_err(), "one or the other");
    }

    #[test]
    fn the_store_url_can_come_from_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("store");
        let url = "postgres://mt:s3cret@db:5432/mt";
        std::fs::write(&path, format!("{url}\n")).unwrap();
        let file = serve(&["--store-file", path.to_str().unwrap()]);
        let cluster = file.cluster().unwrap().expect("the shared store");
        assert_eq!(cluster.database_url, url, "read and trimmed");
        assert!(serve(&[]).cluster().unwrap().is_none(), "sqlite by default");

        std::fs::write(&path, "mysql://x\n").unwrap();
        let err = format!("{:#}", file.cluster().unwrap_err());
        assert!(
            err.contains("--store-file") && !err.contains("mysql"),
            "{err}"
        );
        std::fs::write(&path, " \n").unwrap();
        let err = format!("{:#}", file.cluster().unwrap_err());
        assert!(
            err.contains("--store-file") && err.contains("empty"),
            "{err}"
        );
        std::fs::remove_file(&path).unwrap();
        let err = format!("{:#}", file.cluster().unwrap_err());
        assert!(err.contains("reading --store-file"), "{err}");

        let both = [
            "material-transfer",
            "serve",
            "--store",
            url,
            "--store-file",
            "f",
        ];
        let err = Cli::try_parse_from(both).unwrap_err().to_string();
        assert!(
            err.contains("--store-file") && err.contains("--store "),
            "{err}"
        );
    }
}
