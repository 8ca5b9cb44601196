//! Replicas on PostgreSQL: three real servers on one database and one shared files folder (the
//! tiny bundle). Jobs submitted to any replica spread over all of them and none runs twice;
//! events stream and results download from replicas that did not run the job; a replica killed
//! with kill -9 mid-job has its job taken over by another one once its lease expires, and the
//! result is byte for byte the uninterrupted one, and its webhook events all arrive though the
//! replica that took it in died too. PostgreSQL comes from `common::pg`.

use crate::common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{pg, tiny_bundle, Server};

const LONG: Duration = Duration::from_secs(300);
/// The kill -9 test's job: a GAN prior, a refinement, previews and every format, so a
/// takeover that lost or rewrote any file is caught.
const SPEC: &str = r#"{"projection": {"iterations": 20}, "transfer": {"iterations": 60}, "refine": {"iterations": 20},
                       "prior": "gan", "seed": 11, "preview_every": 15, "outputs": {"formats": ["png8", "png16", "exr"]}}"#;
const STAGES: [(&str, u64); 3] = [("projection", 20), ("transfer", 60), ("refine", 20)];
/// Short, so a takeover comes soon after the kill.
const LEASE_SECS: &str = "2";

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/material")
        .join(name)
}

fn submit(server: &Server) -> String {
    submit_spec(server, SPEC)
}

fn submit_spec(server: &Server, spec: &str) -> String {
    let r = server.curl(
        &[
            "-X",
            "POST",
            "-F",
            &format!("spec={spec};type=application/json"),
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
        assert_eq!(r.status, 200, "{name} of {id}");
        assert_eq!(f["bytes"].as_u64(), Some(r.body.len() as u64), "{name}");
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

fn start_replica(bundle: &Path, data: &Path, url: &str, name: &str) -> Server {
    // r2 reads the URL from a file, as the deployments give it (a secret mounted as a file).
    let file = data.join("store_url");
    let (flag, store) = if name == "r2" {
        std::fs::write(&file, format!("{url}\n")).unwrap();
        ("--store-file", file.display().to_string())
    } else {
        ("--store", url.to_string())
    };
    Server::start_in(
        bundle,
        data,
        &[
            flag,
            &store,
            "--replica-id",
            name,
            "--lease-secs",
            LEASE_SECS,
            "--webhook-secret",
            common::receiver::SECRET,
            "--webhook-allowed-hosts",
            "127.0.0.1",
            "--webhook-timeout-secs",
            "2",
        ],
    )
}

/// `state` events of a job with state `running`, from its event stream (which ends after
/// the job's end event).
fn runs(server: &Server, id: &str) -> (usize, String) {
    let stream = server.curl(&["-N"], &format!("/jobs/{id}/events"));
    let text = String::from_utf8_lossy(&stream.body).to_string();
    let starts = text
        .lines()
        .filter(|l| l.starts_with("data:") && l.contains("\"state\":\"running\""))
        .count();
    (starts, text)
}

#[test]
fn replicas_share_the_queue_and_take_over_a_killed_replicas_job() {
    let Some(bundle) = tiny_bundle() else { return };
    let Some(db) = pg::postgres() else { return };
    let data = tempfile::tempdir().unwrap();
    let names = ["r1", "r2", "r3"];
    let mut replicas: Vec<Server> = names
        .iter()
        .map(|n| start_replica(&bundle, data.path(), &db.url, n))
        .collect();
    for r in &replicas {
        r.poll_json("/ready", LONG, |v| v["ready"] == true);
    }

    // Six identical jobs, two submitted to each replica.
    let ids: Vec<String> = (0..6).map(|i| submit(&replicas[i % 3])).collect();
    let mut per_replica: BTreeMap<String, usize> = BTreeMap::new();
    let mut runner_of = BTreeMap::new();
    for (i, id) in ids.iter().enumerate() {
        // Polled on a replica the job was not submitted to.
        let job = wait_terminal(&replicas[(i + 1) % 3], id);
        assert_eq!(job["state"], "succeeded", "{job}");
        assert_eq!(job["attempts"], 1, "ran more than once: {job}");
        let ran_on = job["replica"].as_str().expect("the replica that ran it");
        *per_replica.entry(ran_on.to_string()).or_default() += 1;
        runner_of.insert(id.clone(), ran_on.to_string());
    }
    println!("jobs per replica: {per_replica:?}");
    assert!(
        per_replica.len() >= 2,
        "all jobs ran on one replica: {per_replica:?}"
    );
    // Each job started exactly once, as its events say (streamed from another replica than
    // the one that ran it), and every result is the same bytes, wherever it ran.
    let reference = outputs(&replicas[0], &ids[0]);
    assert!(reference.contains_key("albedo.png") && reference.contains_key("report.json"));
    for id in &ids {
        let other = names
            .iter()
            .position(|n| *n != runner_of[id])
            .expect("another replica");
        let (starts, text) = runs(&replicas[other], id);
        assert_eq!(starts, 1, "job {id} started {starts} times:\n{text}");
        assert!(text.contains("event: end"), "{text}");
        assert_eq!(
            outputs(&replicas[other], id),
            reference,
            "job {id} differs from job {}",
            ids[0]
        );
    }

    // kill -9 the replica that runs a job, past the first checkpoint of its transfer stage, and
    // the one it was submitted to (if another): the job's webhook events must still all arrive.
    let receiver = common::receiver::Receiver::start(0);
    let hooked = format!(
        r#"{}, "webhook": "{}", "webhook_events": ["state", "end"]}}"#,
        SPEC.trim_end().strip_suffix('}').unwrap(),
        receiver.url("/hook")
    );
    let id = submit_spec(&replicas[0], &hooked);
    let deadline = Instant::now() + LONG;
    let (victim, at) = loop {
        let job = replicas[0].curl(&[], &format!("/jobs/{id}")).json();
        assert_ne!(job["state"], "failed", "{job}");
        assert_ne!(job["state"], "succeeded", "finished before the kill: {job}");
        let it = job["progress"]["iteration"].as_u64().unwrap_or(0);
        if job["phase"] == "transfer" && it > 15 {
            let name = job["replica"].as_str().unwrap().to_string();
            break (names.iter().position(|n| *n == name).unwrap(), job);
        }
        assert!(Instant::now() < deadline, "no progress: {job}");
        std::thread::sleep(Duration::from_millis(10));
    };
    let survivor = (1..3).find(|i| *i != victim).unwrap();
    // A stream opened on a surviving replica before the kill must follow the job through the
    // takeover to its end.
    let stream_from = replicas[survivor].base.clone();
    let stream_path = format!("/jobs/{id}/events");
    let stream = std::thread::spawn(move || {
        let out = std::process::Command::new("curl")
            .args(["-sS", "-N", "--max-time", "300"])
            .arg(format!("{stream_from}{stream_path}"))
            .output()
            .expect("curl");
        String::from_utf8_lossy(&out.stdout).to_string()
    });
    std::thread::sleep(Duration::from_millis(200));
    replicas[victim].kill9();
    replicas[0].kill9();
    let killed = Instant::now();
    println!(
        "killed replica {} at {} {}/{}",
        names[victim], at["phase"], at["progress"]["iteration"], at["progress"]["total"]
    );
    let taken = replicas[survivor].poll_json(&format!("/jobs/{id}"), LONG, |v| {
        v["replica"].as_str().is_some_and(|r| r != names[victim]) || v["state"] != "running"
    });
    let takeover = killed.elapsed();
    assert_eq!(taken["state"], "running", "{taken}");
    println!(
        "taken over by {} {:.1} s after the kill (lease {LEASE_SECS} s)",
        taken["replica"],
        takeover.as_secs_f64()
    );
    let job = wait_terminal(&replicas[survivor], &id);
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    assert_ne!(job["replica"], names[victim], "{job}");
    let report = replicas[survivor]
        .curl(&[], &format!("/jobs/{id}/files/report.json"))
        .json();
    let transfer = &report["stages"]["transfer"];
    assert!(
        transfer["iterations_this_run"].as_u64() < transfer["iterations"].as_u64(),
        "the transfer started over instead of resuming from its checkpoint: {transfer}"
    );
    let resumed = outputs(&replicas[survivor], &id);
    let differing: BTreeSet<&String> = reference
        .keys()
        .chain(resumed.keys())
        .filter(|k| reference.get(*k) != resumed.get(*k))
        .collect();
    assert!(
        differing.is_empty(),
        "the taken-over job differs from the uninterrupted run: {differing:?}"
    );
    let text = stream.join().unwrap();
    assert!(
        text.contains("took the job over") && text.contains("event: end"),
        "the stream on {} did not follow the takeover:\n{text}",
        names[survivor]
    );
    // Every event the webhook asks for arrives at least once, under its own webhook-id.
    let events = replicas[survivor]
        .curl(&["-N"], &format!("/jobs/{id}/events"))
        .body;
    let wanted: BTreeSet<String> = String::from_utf8_lossy(&events)
        .lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .filter_map(|d| serde_json::from_str::<serde_json::Value>(d.trim()).ok())
        .filter(|e| e["kind"] == "state" || e["kind"] == "end")
        .map(|e| format!("msg_{id}_{}", e["id"]))
        .collect();
    let deadline = Instant::now() + LONG;
    loop {
        let got: BTreeSet<String> = receiver
            .deliveries()
            .into_iter()
            .filter(|d| d.answered == 204 && d.signed)
            .map(|d| d.id)
            .collect();
        if got.is_superset(&wanted) {
            println!(
                "webhook: {} events, each delivered ({} deliveries in all)",
                wanted.len(),
                receiver.deliveries().len()
            );
            break;
        }
        assert!(
            Instant::now() < deadline,
            "webhook events lost: {:?}",
            wanted.difference(&got).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let done: u64 = STAGES.iter().map(|s| s.1).sum();
    println!(
        "resumed job: {} files byte-identical to the uninterrupted run; {done} iterations, transfer resumed at {}",
        resumed.len(),
        transfer["iterations"].as_u64().unwrap_or(0) - transfer["iterations_this_run"].as_u64().unwrap_or(0)
    );
    drop(replicas);
}
