//! End to end with curl against the real binary on the tiny bundle: idempotent submission, JSON
//! logs with the job id on every line of a job, Prometheus metrics of a finished job, webhooks
//! to a receiver on loopback, also across a kill -9.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{tiny_bundle, Server};

const LONG: Duration = Duration::from_secs(300);
const SPEC: &str = r#"spec={"projection": {"iterations": 2}, "transfer": {"iterations": 3}, "refine": null, "seed": 3};type=application/json"#;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/material")
        .join(name)
}

fn submit(server: &Server, extra: &[&str]) -> common::Curl {
    let albedo = format!("albedo=@{}", fixture("brick_128.png").display());
    let target = format!("target=@{}", fixture("gravel_128.png").display());
    let mut args = vec!["-X", "POST", "-F", SPEC, "-F", &albedo, "-F", &target];
    args.extend_from_slice(extra);
    server.curl(&args, "/jobs")
}

fn wait_terminal(server: &Server, id: &str) -> serde_json::Value {
    server.poll_json(&format!("/jobs/{id}"), LONG, |v| {
        matches!(
            v["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        )
    })
}

#[test]
fn a_retried_submission_with_its_idempotency_key_gets_the_same_job() {
    let Some(bundle) = tiny_bundle() else { return };
    let data = tempfile::tempdir().unwrap();
    let key = ["-H", "Idempotency-Key: 2f6c1f5e-retry-test"];
    let id = {
        let server = Server::start_in(&bundle, data.path(), &[]);
        let first = submit(&server, &key);
        assert_eq!(
            first.status,
            202,
            "{}",
            String::from_utf8_lossy(&first.body)
        );
        let id = first.json()["id"].as_str().unwrap().to_string();
        let again = submit(&server, &key);
        assert_eq!(again.status, 200);
        assert_eq!(again.header("idempotent-replayed"), Some("true"));
        assert_eq!(again.json()["id"], id.as_str());
        assert_eq!(wait_terminal(&server, &id)["state"], "succeeded");
        id
    };
    // After a restart the key still names the job; another body under it is refused.
    let server = Server::start_in(&bundle, data.path(), &[]);
    let again = submit(&server, &key);
    assert_eq!(
        (again.status, again.json()["id"].as_str()),
        (200, Some(id.as_str()))
    );
    let other = format!("normal=@{}", fixture("gravel_128.png").display());
    let mut args = key.to_vec();
    args.extend(["-F", other.as_str()]);
    submit(&server, &args).expect_error(409, "idempotency_key_reused");
    let list = server.curl(&[], "/jobs").json();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 1, "{list}");
}

#[test]
fn json_logs_carry_the_job_id_on_every_line_of_the_job() {
    let Some(bundle) = tiny_bundle() else { return };
    let mut server = Server::start(&bundle, &["--log-format", "json"]);
    let r = submit(&server, &[]);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    assert_eq!(wait_terminal(&server, &id)["state"], "succeeded");
    let metrics = server.curl(&[], "/metrics");
    assert_eq!(metrics.status, 200);
    let text = String::from_utf8_lossy(&metrics.body).to_string();
    assert!(
        text.lines()
            .any(|l| l == "material_transfer_jobs_finished_total{state=\"succeeded\"} 1"),
        "{text}"
    );
    assert!(server.terminate(Duration::from_secs(30)));

    let log = server.log();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    let job_span = |v: &serde_json::Value| v["span"]["name"] == "job";
    let of_job: Vec<&serde_json::Value> = lines.iter().filter(|v| job_span(v)).collect();
    // Queued (API thread), started and succeeded (worker): all in the job's span.
    for message in ["job queued", "job started", "job succeeded"] {
        assert!(
            of_job.iter().any(|v| v["fields"]["message"] == message),
            "no `{message}` line in the job's span:\n{log}"
        );
    }
    for v in &of_job {
        assert_eq!(v["span"]["id"], id.as_str(), "{v}");
    }
    // Every line the worker wrote while it ran the job is in the job's span.
    let worker: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|v| v["threadName"] == "worker-0")
        .collect();
    let start = worker
        .iter()
        .position(|v| v["fields"]["message"] == "job started")
        .expect("job started");
    let end = worker
        .iter()
        .position(|v| v["fields"]["message"] == "job succeeded")
        .expect("job succeeded");
    for v in &worker[start..=end] {
        assert!(
            job_span(v) && v["span"]["id"] == id.as_str(),
            "a line of the job without its id: {v}"
        );
    }
    // Any line that names the job does so through the span.
    for (line, v) in log.lines().zip(&lines) {
        if line.contains(&id) && !job_span(v) {
            assert!(
                v["spans"]
                    .as_array()
                    .is_some_and(|s| s.iter().any(|s| s["id"] == id.as_str())),
                "{line}"
            );
        }
    }
}

#[test]
fn webhooks_reach_an_allowed_receiver_and_private_hosts_are_refused() {
    let Some(bundle) = tiny_bundle() else { return };
    let receiver = common::receiver::Receiver::start(1);
    let server = Server::start(
        &bundle,
        &[
            "--webhook-secret",
            common::receiver::SECRET,
            "--webhook-allowed-hosts",
            "127.0.0.1",
            "--webhook-backoff-ms",
            "50",
        ],
    );
    let url = receiver.url("/material-done");
    let spec = format!(
        r#"spec={{"projection": {{"iterations": 2}}, "transfer": {{"iterations": 3}}, "refine": null, "seed": 3, "webhook": "{url}"}};type=application/json"#
    );
    let albedo = format!("albedo=@{}", fixture("brick_128.png").display());
    let target = format!("target=@{}", fixture("gravel_128.png").display());
    let r = server.curl(
        &["-X", "POST", "-F", &spec, "-F", &albedo, "-F", &target],
        "/jobs",
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    assert_eq!(
        r.json()["spec"]["webhook"]["events"],
        serde_json::json!(["end"])
    );
    let job = wait_terminal(&server, &id);
    assert_eq!(job["state"], "succeeded");
    // The job resource says how the result compares with its photo and input.
    let q = &job["quality"];
    for k in ["input", "colour_match", "output"] {
        assert!(q["texture"][k].as_f64().is_some_and(|v| v > 0.0), "{job}");
    }
    assert!(
        q["structure"]["mean"]
            .as_f64()
            .is_some_and(|v| v.abs() <= 1.0),
        "{job}"
    );
    assert!(q["seam_z"]["output"].is_number(), "{job}");
    let record = server.poll_json(&format!("/jobs/{id}/webhooks"), LONG, |v| {
        v["deliveries"]
            .as_array()
            .is_some_and(|d| d.iter().any(|x| x["delivered"] == true))
    });
    let d = record["deliveries"].as_array().unwrap();
    assert_eq!(d.len(), 2, "one failed attempt, one delivered: {record}");
    assert_eq!(
        (d[0]["status"].as_u64(), d[1]["status"].as_u64()),
        (Some(500), Some(204))
    );
    let seen = receiver.deliveries();
    assert_eq!(seen.len(), 2);
    assert!(seen.iter().all(|s| s.signed), "{seen:?}");
    assert_eq!(seen[0].id, seen[1].id);
    assert_eq!(seen[1].body["data"]["state"], "succeeded");

    // A host on the server's own network that is not allowed: refused before anything is sent.
    let private = r#"spec={"webhook": "http://192.168.0.10/hook"};type=application/json"#;
    server
        .curl(&["-X", "POST", "-F", private, "-F", &target], "/jobs")
        .expect_error(422, "webhook_not_allowed");
    let local = r#"spec={"webhook": "http://localhost:1/hook"};type=application/json"#;
    server
        .curl(&["-X", "POST", "-F", local, "-F", &target], "/jobs")
        .expect_error(422, "webhook_not_allowed");
}

#[test]
fn a_webhook_retried_when_the_server_is_killed_arrives_after_the_restart() {
    let Some(bundle) = tiny_bundle() else { return };
    let receiver = common::receiver::Receiver::start(usize::MAX);
    let data = tempfile::tempdir().unwrap();
    let flags = [
        "--webhook-secret",
        common::receiver::SECRET,
        "--webhook-allowed-hosts",
        "127.0.0.1",
        "--webhook-backoff-ms",
        "100",
        "--webhook-attempts",
        "20",
    ];
    let mut server = Server::start_in(&bundle, data.path(), &flags);
    let url = receiver.url("/hook");
    let spec = format!(
        r#"spec={{"projection": {{"iterations": 2}}, "transfer": {{"iterations": 3}}, "refine": null, "seed": 3, "webhook": "{url}", "webhook_events": ["state", "end"]}};type=application/json"#
    );
    let albedo = format!("albedo=@{}", fixture("brick_128.png").display());
    let target = format!("target=@{}", fixture("gravel_128.png").display());
    let r = server.curl(
        &["-X", "POST", "-F", &spec, "-F", &albedo, "-F", &target],
        "/jobs",
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    // The receiver is down: the job is over and its first event's delivery is being retried
    // when the server dies.
    assert_eq!(wait_terminal(&server, &id)["state"], "succeeded");
    server.poll_json(&format!("/jobs/{id}/webhooks"), LONG, |v| {
        v["deliveries"].as_array().is_some_and(|d| d.len() >= 2)
    });
    server.kill9();

    receiver.recover();
    let server = Server::start_in(&bundle, data.path(), &flags);
    assert_eq!(wait_terminal(&server, &id)["state"], "succeeded");
    let record = server.poll_json(&format!("/jobs/{id}/webhooks"), LONG, |v| {
        v["deliveries"].as_array().is_some_and(|d| {
            d.iter()
                .any(|x| x["type"] == "job.end" && x["delivered"] == true)
        })
    });
    // Every state event and the end arrived, each under one webhook-id, in order.
    let delivered: Vec<(String, String)> = receiver
        .deliveries()
        .into_iter()
        .filter(|d| d.answered == 204)
        .map(|d| {
            let what = d.body["data"]["state"].as_str().unwrap_or("").to_string();
            (format!("{} {what}", d.body["type"].as_str().unwrap()), d.id)
        })
        .collect();
    let kinds: Vec<&str> = delivered.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(kinds.first(), Some(&"job.state queued"), "{record}");
    assert_eq!(kinds.last(), Some(&"job.end succeeded"), "{record}");
    assert!(kinds.contains(&"job.state succeeded"), "{kinds:?}");
    let mut ids: Vec<&String> = delivered.iter().map(|(_, id)| id).collect();
    ids.dedup();
    assert_eq!(
        ids.len(),
        delivered.len(),
        "an event delivered twice: {delivered:?}"
    );
    let failed = receiver.deliveries()[0].id.clone();
    assert_eq!(
        delivered[0].1, failed,
        "the retried event kept its webhook-id"
    );
}
