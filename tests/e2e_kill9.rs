//! kill -9 at random moments of a job, then a restart on the same data folder: the resumed job
//! must give byte for byte the outputs of the same job run without interruption. The kill points
//! come from a seed printed in the output; `MT_KILL_SEED=<n>` repeats them.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{tiny_bundle, Server};

const LONG: Duration = Duration::from_secs(300);
/// The stages in order with their iterations (the tiny bundle, GAN prior, refined).
const STAGES: [(&str, u64); 3] = [("projection", 20), ("transfer", 60), ("refine", 20)];
/// Previews land in the outputs too, so a resume that rewrote or lost one is caught.
const SPEC: &str = r#"{"projection": {"iterations": 20}, "transfer": {"iterations": 60}, "refine": {"iterations": 20},
                       "prior": "gan", "seed": 11, "preview_every": 15, "outputs": {"formats": ["png8", "png16", "exr"]}}"#;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/material")
        .join(name)
}

fn submit(server: &Server) -> String {
    let r = server.curl(
        &[
            "-X",
            "POST",
            "-F",
            &format!("spec={SPEC};type=application/json"),
            "-F",
            &format!("albedo=@{}", fixture("brick_128.png").display()),
            "-F",
            &format!("target=@{}", fixture("gravel_128.png").display()),
        ],
        "/jobs",
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    r.json()["id"].as_str().unwrap().to_string()
}

fn wait_terminal(server: &Server, id: &str) -> serde_json::Value {
    server.poll_json(&format!("/jobs/{id}"), LONG, |v| {
        matches!(
            v["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        )
    })
}

/// Every output of a succeeded job by name; `report.json` without its timings.
fn outputs(server: &Server, id: &str) -> BTreeMap<String, Vec<u8>> {
    let result = server.curl(&[], &format!("/jobs/{id}/result")).json();
    let mut files = BTreeMap::new();
    for f in result["files"].as_array().expect("files") {
        let name = f["name"].as_str().unwrap().to_string();
        let r = server.curl(&[], &format!("/jobs/{id}/files/{name}"));
        assert_eq!(r.status, 200, "{name}");
        let bytes = if name == "report.json" {
            let mut report: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
            strip_timings(&mut report);
            serde_json::to_vec_pretty(&report).unwrap()
        } else {
            r.body
        };
        files.insert(name, bytes);
    }
    files
}

/// Wall-clock and memory measures and the iterations each process ran differ between an interrupted run
/// and an uninterrupted one; everything else in the report must not.
fn strip_timings(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(map) => {
            map.retain(|k, _| {
                !(k.contains("seconds") || k.starts_with("rss_") || k == "iterations_this_run")
            });
            map.values_mut().for_each(strip_timings);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(strip_timings),
        _ => {}
    }
}

/// Iterations done over all stages, from a job resource.
fn done(job: &serde_json::Value) -> u64 {
    let phase = job["phase"].as_str().unwrap_or("");
    let it = job["progress"]["iteration"].as_u64().unwrap_or(0);
    let mut before = 0;
    for (name, n) in STAGES {
        if name == phase {
            return before + it;
        }
        before += n;
    }
    if matches!(phase, "writing" | "done") {
        before
    } else {
        0
    }
}

fn kill_seed() -> u64 {
    let seed = std::env::var("MT_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
                % 1_000_000_007
        });
    println!("kill points from seed {seed} (MT_KILL_SEED={seed} repeats them)");
    seed
}

/// The engine writes a checkpoint every this many iterations of a stage.
const CHECKPOINT_EVERY: u64 = 10;

/// Kill points (iterations over all stages): one past the first checkpoint of each stage, so
/// every stage's resume from its own checkpoint is tried, then one anywhere in 1..total.
fn kill_points(seed: u64, total: u64) -> Vec<u64> {
    let mut state = seed | 1;
    let mut draw = |n: u64| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state % n
    };
    let mut points = Vec::new();
    let mut start = 0;
    for (_, n) in STAGES {
        // Past the checkpoint's own iteration (progress reports it before the checkpoint is
        // written), and a few short of the stage's end: the kill lands a little after the point.
        points.push(start + CHECKPOINT_EVERY + 1 + draw(n - CHECKPOINT_EVERY - 5));
        start += n;
    }
    loop {
        let p = 1 + draw(total - 1);
        if !points.contains(&p) {
            points.push(p);
            return points;
        }
    }
}

#[test]
fn kill_9_at_random_points_then_resume_gives_the_uninterrupted_result() {
    let Some(bundle) = tiny_bundle() else { return };
    let total: u64 = STAGES.iter().map(|s| s.1).sum();

    let reference = {
        let server = Server::start(&bundle, &[]);
        let id = submit(&server);
        let job = wait_terminal(&server, &id);
        assert_eq!(job["state"], "succeeded", "{job}\n{}", server.log());
        outputs(&server, &id)
    };
    assert!(reference.contains_key("albedo.png") && reference.contains_key("report.json"));

    let seed = kill_seed();
    let mut verdicts = Vec::new();
    for (trial, point) in kill_points(seed, total).into_iter().enumerate() {
        let data = tempfile::tempdir().unwrap();
        let mut server = Server::start_in(&bundle, data.path(), &[]);
        let id = submit(&server);
        // Poll tightly so the kill lands close to the point drawn.
        let deadline = Instant::now() + LONG;
        let at = loop {
            let job = server.curl(&[], &format!("/jobs/{id}")).json();
            assert_ne!(job["state"], "failed", "{job}\n{}", server.log());
            if done(&job) >= point || job["state"] == "succeeded" {
                break job;
            }
            assert!(Instant::now() < deadline, "no progress: {job}");
            std::thread::sleep(Duration::from_millis(10));
        };
        server.kill9();
        let killed_at = format!(
            "{} {}/{} (drawn: {point} of {total})",
            at["phase"].as_str().unwrap_or("?"),
            at["progress"]["iteration"],
            at["progress"]["total"]
        );

        let server = Server::start_in(&bundle, data.path(), &[]);
        let job = wait_terminal(&server, &id);
        assert_eq!(job["state"], "succeeded", "{job}\n{}", server.log());
        let report = server
            .curl(&[], &format!("/jobs/{id}/files/report.json"))
            .json();
        if at["state"] != "succeeded" {
            assert!(job["attempts"].as_u64() >= Some(2), "not resumed: {job}");
        }
        // Past a checkpoint the stage goes on from it instead of starting over. Iteration 10 is
        // reported before its checkpoint is written; iteration 11 only after.
        let phase = at["phase"].as_str().unwrap_or("");
        let it = at["progress"]["iteration"].as_u64().unwrap_or(0);
        let from_checkpoint = STAGES.iter().any(|s| s.0 == phase) && it > CHECKPOINT_EVERY;
        if from_checkpoint {
            let stage = &report["stages"][phase];
            assert!(
                stage["iterations_this_run"].as_u64() < stage["iterations"].as_u64(),
                "{phase} started over after the kill at {it}: {stage}"
            );
        }
        let resumed = outputs(&server, &id);
        let differing: Vec<&String> = reference
            .keys()
            .chain(resumed.keys())
            .filter(|k| reference.get(*k) != resumed.get(*k))
            .collect();
        let same = differing.is_empty();
        println!(
            "trial {}: killed at {killed_at}, attempts {}, {}, {} files {}",
            trial + 1,
            job["attempts"],
            if from_checkpoint {
                "resumed from its checkpoint"
            } else {
                "before its stage's first periodic checkpoint"
            },
            resumed.len(),
            if same {
                "byte-identical to the uninterrupted run".to_string()
            } else {
                format!("DIFFERENT: {differing:?}")
            }
        );
        verdicts.push((
            killed_at,
            differing.into_iter().cloned().collect::<Vec<_>>(),
        ));
    }
    let failed: Vec<_> = verdicts.iter().filter(|v| !v.1.is_empty()).collect();
    assert!(
        failed.is_empty(),
        "resumed results differ from the uninterrupted run (seed {seed}): {failed:?}"
    );
}
