//! Routes in-process for what an asset backend needs around the job life cycle: idempotent
//! submission, metrics, the served contract, webhooks.

use crate::common;

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use common::fixtures::{self, Form};
use common::inproc::{Options, Reply, Script, TestApp};

const FAST: &str = r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 4}, "seed": 5}"#;

/// POST /jobs with `headers` (name, value).
async fn submit_with(app: &TestApp, form: Form, headers: &[(&str, &str)]) -> Reply {
    let (ct, body) = form.finish();
    let mut req = Request::post("/jobs")
        .header("content-type", ct)
        .header("content-length", body.len());
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    app.send(req.body(Body::from(body)).unwrap()).await
}

fn keyed(keys: &str) -> Options {
    Options {
        access: material_transfer::api::Access {
            keys: Some(material_transfer::api::ApiKeys::parse(keys).unwrap()),
            ..Default::default()
        },
        ..Options::default()
    }
}

fn sha256_hex(key: &str) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(key.as_bytes()))
}

async fn job_count(app: &TestApp, auth: &[(&str, &str)]) -> usize {
    let mut req = Request::get("/jobs?limit=100");
    for (k, v) in auth {
        req = req.header(*k, *v);
    }
    let r = app.send(req.body(Body::empty()).unwrap()).await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    r.json()["jobs"].as_array().unwrap().len()
}

#[tokio::test]
async fn the_same_key_and_request_give_the_first_job_back() {
    let app = TestApp::new(Options::default());
    let key = [("idempotency-key", "order-17")];
    let first = submit_with(&app, fixtures::simple_form(FAST), &key).await;
    assert_eq!(first.status, StatusCode::ACCEPTED, "{}", first.text());
    assert!(first.headers.get("idempotent-replayed").is_none());
    let id = first.json()["id"].as_str().unwrap().to_string();

    // A retry (same parts; a client library may pick another boundary) while the job runs or
    // after it finished: the same job, nothing queued.
    let again = submit_with(&app, fixtures::simple_form(FAST), &key).await;
    assert_eq!(again.status, StatusCode::OK, "{}", again.text());
    assert_eq!(again.json()["id"], id.as_str());
    assert_eq!(again.headers["idempotent-replayed"], "true");
    assert_eq!(again.headers["location"], format!("/jobs/{id}"));
    app.wait_state(&id, "succeeded").await;
    let after = submit_with(&app, fixtures::simple_form(FAST), &key).await;
    assert_eq!(
        (after.status, after.json()["state"].as_str()),
        (StatusCode::OK, Some("succeeded"))
    );
    assert_eq!(job_count(&app, &[]).await, 1);

    // Another spec, or other bytes in an upload, under the same key: 409.
    let other_spec =
        r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 4}, "seed": 6}"#;
    let r = submit_with(&app, fixtures::simple_form(other_spec), &key).await;
    let body = r.expect_error(409, "idempotency_key_reused", None);
    assert!(body["message"].as_str().unwrap().contains(&id), "{body}");
    let other_file = Form::new()
        .text("spec", FAST)
        .file("albedo", "albedo.png", &fixtures::png_rgb(16, 17))
        .file("target", "t.jpg", &fixtures::jpeg(16, 16));
    submit_with(&app, other_file, &key)
        .await
        .expect_error(409, "idempotency_key_reused", None);
    assert_eq!(job_count(&app, &[]).await, 1);

    // Without a key, or with another one, the same request is a new job.
    let fresh = submit_with(&app, fixtures::simple_form(FAST), &[]).await;
    assert_eq!(fresh.status, StatusCode::ACCEPTED);
    let other_key = submit_with(
        &app,
        fixtures::simple_form(FAST),
        &[("idempotency-key", "order-18")],
    )
    .await;
    assert_eq!(other_key.status, StatusCode::ACCEPTED);
    assert_ne!(other_key.json()["id"], id.as_str());

    // A deleted job frees its key.
    let r = app
        .request(axum::http::Method::DELETE, &format!("/jobs/{id}"))
        .await;
    assert_eq!(r.status, StatusCode::NO_CONTENT);
    let reborn = submit_with(&app, fixtures::simple_form(other_spec), &key).await;
    assert_eq!(reborn.status, StatusCode::ACCEPTED, "{}", reborn.text());
    assert_ne!(reborn.json()["id"], id.as_str());
}

#[tokio::test]
async fn malformed_keys_are_refused_before_the_body_counts() {
    let app = TestApp::new(Options::default());
    let long = "k".repeat(256);
    for bad in ["", "a b", long.as_str(), "tab\tkey"] {
        let r = submit_with(
            &app,
            fixtures::simple_form(FAST),
            &[("idempotency-key", bad)],
        )
        .await;
        // A header's fault, named as one (it was `invalid_query`).
        r.expect_error(400, "invalid_header", Some("Idempotency-Key"));
    }
    let max = "k".repeat(255);
    let r = submit_with(
        &app,
        fixtures::simple_form(FAST),
        &[("idempotency-key", &max)],
    )
    .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
}

#[tokio::test]
async fn keys_belong_to_their_api_key() {
    let keys = format!(
        "alice {}\nbob {}\n",
        sha256_hex("alice-key"),
        sha256_hex("bob-key")
    );
    let app = TestApp::new(keyed(&keys));
    let alice = [
        ("authorization", "Bearer alice-key"),
        ("idempotency-key", "k1"),
    ];
    let bob = [
        ("authorization", "Bearer bob-key"),
        ("idempotency-key", "k1"),
    ];
    let a = submit_with(&app, fixtures::simple_form(FAST), &alice).await;
    assert_eq!(a.status, StatusCode::ACCEPTED, "{}", a.text());
    // Bob's k1 is his own: a new job, even with another request than Alice's.
    let b = submit_with(&app, fixtures::simple_form("{}"), &bob).await;
    assert_eq!(b.status, StatusCode::ACCEPTED, "{}", b.text());
    assert_ne!(a.json()["id"], b.json()["id"]);
    let again = submit_with(&app, fixtures::simple_form(FAST), &alice).await;
    assert_eq!(again.status, StatusCode::OK);
    assert_eq!(again.json()["id"], a.json()["id"]);
    assert_eq!(job_count(&app, &alice[..1]).await, 1);
}

#[tokio::test]
async fn a_key_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().to_path_buf();
    let first = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    let key = [("idempotency-key", "nightly-42")];
    let r = submit_with(&first, fixtures::simple_form(FAST), &key).await;
    assert_eq!(r.status, StatusCode::ACCEPTED);
    let id = r.json()["id"].as_str().unwrap().to_string();
    first.wait_state(&id, "succeeded").await;
    let dir = first.stop().await;
    assert_eq!(dir.path(), path);

    let second = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    let r = submit_with(&second, fixtures::simple_form(FAST), &key).await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert_eq!(r.json()["id"], id.as_str());
    submit_with(&second, fixtures::simple_form("{}"), &key)
        .await
        .expect_error(409, "idempotency_key_reused", None);
}

/// The value of the sample `name` (with its labels, as written) in a Prometheus text body.
fn sample(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("no sample {name} in\n{text}"))
}

#[tokio::test]
async fn metrics_count_jobs_steps_and_uploads() {
    let app = TestApp::new(Options::default());
    let before = app.get("/metrics").await;
    assert_eq!(before.status, StatusCode::OK);
    assert!(before.headers["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain; version=0.0.4"));
    let text = before.text();
    assert_eq!(sample(&text, "material_transfer_queue_depth"), 0.0);
    assert_eq!(
        sample(
            &text,
            "material_transfer_jobs_finished_total{state=\"succeeded\"}"
        ),
        0.0
    );
    assert_eq!(sample(&text, "material_transfer_upload_bytes_count"), 0.0);

    // One job held at its first iteration, one queued behind it.
    app.script.gate.close();
    let running = app.submit_ok(FAST).await;
    let queued = app.submit_ok(FAST).await;
    app.wait_state(&running, "running").await;
    let text = app.get("/metrics").await.text();
    assert_eq!(sample(&text, "material_transfer_queue_depth"), 1.0);
    assert_eq!(sample(&text, "material_transfer_jobs_running"), 1.0);
    assert_eq!(sample(&text, "material_transfer_upload_bytes_count"), 2.0);
    let (_, body) = fixtures::simple_form(FAST).finish();
    // The parts' bytes, without the multipart framing.
    let sum = sample(&text, "material_transfer_upload_bytes_sum");
    assert!(sum > 0.0 && sum < 2.0 * body.len() as f64, "{sum}");

    let r = app
        .request(axum::http::Method::POST, &format!("/jobs/{queued}/cancel"))
        .await;
    assert_eq!(r.status, StatusCode::OK);
    app.script.gate.open();
    app.wait_state(&running, "succeeded").await;
    let text = app.get("/metrics").await.text();
    assert_eq!(
        sample(
            &text,
            "material_transfer_jobs_finished_total{state=\"succeeded\"}"
        ),
        1.0
    );
    assert_eq!(
        sample(
            &text,
            "material_transfer_jobs_finished_total{state=\"canceled\"}"
        ),
        1.0
    );
    assert_eq!(
        sample(
            &text,
            "material_transfer_job_duration_seconds_count{state=\"succeeded\"}"
        ),
        1.0
    );
    assert_eq!(sample(&text, "material_transfer_queue_depth"), 0.0);
    // The fake runner reports every iteration: transfer iterations 2 to 4 each follow a report
    // of the same phase, one step each.
    let steps = sample(
        &text,
        "material_transfer_step_duration_seconds_count{phase=\"transfer\"}",
    );
    assert_eq!(steps, 3.0, "{text}");
    // Every histogram's buckets are cumulative and end at its count.
    let inf = sample(
        &text,
        "material_transfer_job_duration_seconds_bucket{state=\"succeeded\",le=\"+Inf\"}",
    );
    assert_eq!(inf, 1.0);
}

#[tokio::test]
async fn the_contract_is_served_as_json() {
    let app = TestApp::new(Options::default());
    let r = app.get("/openapi.json").await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.headers["content-type"], "application/json");
    let served: serde_json::Value = r.json();
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/proto/openapi.yaml"))
        .unwrap();
    let yaml: serde_json::Value = serde_yaml::from_str(&text).unwrap();
    assert_eq!(served, yaml, "GET /openapi.json is not proto/openapi.yaml");
    assert!(served["paths"]["/metrics"]["get"].is_object());
}

#[tokio::test]
async fn probes_metrics_and_the_contract_need_no_key() {
    let app = TestApp::new(keyed(&format!("alice {}\n", sha256_hex("alice-key"))));
    for path in material_transfer::api::OPEN_PATHS {
        let r = app.get(path).await;
        assert_ne!(r.status, StatusCode::UNAUTHORIZED, "{path}");
    }
    app.get("/jobs")
        .await
        .expect_error(401, "unauthorized", None);
    app.get("/models")
        .await
        .expect_error(401, "unauthorized", None);
}

fn with_webhooks(allowed: &[&str]) -> Options {
    use material_transfer::service::webhook::{Secret, WebhookConfig};
    Options {
        webhooks: WebhookConfig {
            secret: Some(Secret::parse(common::receiver::SECRET).unwrap()),
            allowed_hosts: allowed.iter().map(|s| s.to_string()).collect(),
            max_attempts: 3,
            backoff: Duration::from_millis(20),
            timeout: Duration::from_secs(10),
        },
        ..Options::default()
    }
}

fn webhook_spec(url: &str, events: &str) -> String {
    format!(
        r#"{{"projection": {{"iterations": 2}}, "transfer": {{"iterations": 2}}, "seed": 5, "webhook": "{url}", "webhook_events": {events}}}"#
    )
}

#[tokio::test]
async fn webhooks_to_the_servers_own_network_are_refused_at_submission() {
    let app = TestApp::new(with_webhooks(&[]));
    // Nothing is sent to any of these: the host's addresses are checked before the job exists.
    for url in [
        "http://127.0.0.1:9/hook",
        "http://localhost:9/hook",
        "http://10.0.0.7/hook",
        "http://192.168.1.20/hook",
        "http://169.254.169.254/latest/meta-data",
        "http://[::1]:9/hook",
        "http://0.0.0.0:9/hook",
    ] {
        let r = app
            .submit(fixtures::simple_form(&webhook_spec(url, r#"["end"]"#)))
            .await;
        let body = r.expect_error(422, "webhook_not_allowed", Some("spec.webhook"));
        assert!(
            body["message"].as_str().unwrap().contains("non-public"),
            "{url}: {body}"
        );
    }
    assert_eq!(job_count(&app, &[]).await, 0);
    for (spec, field) in [
        (
            webhook_spec("ftp://example.com/x", r#"["end"]"#),
            "spec.webhook",
        ),
        (
            webhook_spec("http://example.com/x", r#"["done"]"#),
            "spec.webhook_events[0]",
        ),
        (
            webhook_spec("http://example.com/x", "[]"),
            "spec.webhook_events",
        ),
        (
            r#"{"webhook_events": ["end"]}"#.to_string(),
            "spec.webhook_events",
        ),
    ] {
        app.submit(fixtures::simple_form(&spec)).await.expect_error(
            422,
            "invalid_spec",
            Some(field),
        );
    }
    // A server without a secret sends no webhooks.
    let plain = TestApp::new(Options::default());
    plain
        .submit(fixtures::simple_form(&webhook_spec(
            "http://example.com/x",
            r#"["end"]"#,
        )))
        .await
        .expect_error(422, "webhook_not_allowed", Some("spec.webhook"));
    // With an allow-list, only the listed hosts.
    let listed = TestApp::new(with_webhooks(&["hooks.internal"]));
    let r = listed
        .submit(fixtures::simple_form(&webhook_spec(
            "http://127.0.0.1:9/hook",
            r#"["end"]"#,
        )))
        .await;
    let body = r.expect_error(422, "webhook_not_allowed", Some("spec.webhook"));
    assert!(body["message"]
        .as_str()
        .unwrap()
        .contains("--webhook-allowed-hosts"));
}

#[tokio::test]
async fn webhooks_are_signed_retried_and_recorded() {
    let receiver = common::receiver::Receiver::start(1);
    let app = TestApp::new(with_webhooks(&["127.0.0.1"]));
    let spec = webhook_spec(&receiver.url("/hook"), r#"["state", "end"]"#);
    let id = app.submit_ok(&spec).await;
    app.wait_state(&id, "succeeded").await;
    let path = format!("/jobs/{id}/webhooks");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let record = loop {
        let r = app.get(&path).await;
        assert_eq!(r.status, StatusCode::OK, "{}", r.text());
        let v = r.json();
        let ends = v["deliveries"]
            .as_array()
            .unwrap()
            .iter()
            .any(|d| d["type"] == "job.end" && d["delivered"] == true);
        if ends {
            break v;
        }
        assert!(std::time::Instant::now() < deadline, "{v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(record["webhook"]["url"], receiver.url("/hook"));
    let deliveries = record["deliveries"].as_array().unwrap();
    // The first attempt failed (500) and was retried with the same webhook id.
    let first = &deliveries[0];
    assert_eq!(
        (
            first["attempt"].as_u64(),
            first["status"].as_u64(),
            first["delivered"].as_bool()
        ),
        (Some(1), Some(500), Some(false)),
        "{record}"
    );
    assert!(first["retry_in_seconds"].as_f64().unwrap() > 0.0);
    let second = &deliveries[1];
    assert_eq!(second["webhook_id"], first["webhook_id"]);
    assert_eq!(
        (
            second["attempt"].as_u64(),
            second["status"].as_u64(),
            second["delivered"].as_bool()
        ),
        (Some(2), Some(204), Some(true)),
        "{record}"
    );
    // States queued, running, succeeded, then the end: each delivered once.
    let delivered: Vec<&str> = deliveries
        .iter()
        .filter(|d| d["delivered"] == true)
        .map(|d| d["type"].as_str().unwrap())
        .collect();
    assert_eq!(
        delivered,
        ["job.state", "job.state", "job.state", "job.end"],
        "{record}"
    );

    let seen = receiver.deliveries();
    assert_eq!(seen.len(), 5, "{seen:?}");
    assert!(
        seen.iter().all(|d| d.signed && d.path == "/hook"),
        "{seen:?}"
    );
    assert_eq!(seen[0].id, seen[1].id);
    assert_eq!(seen[0].body, seen[1].body, "a retry sends the same body");
    assert_eq!(seen[1].body["type"], "job.state");
    assert_eq!(seen[1].body["data"]["state"], "queued");
    assert_eq!(seen[1].body["data"]["job_id"], id.as_str());
    let end = &seen[4];
    assert_eq!(end.body["type"], "job.end");
    assert_eq!(end.body["data"]["state"], "succeeded");
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64;
    assert!(
        (now - end.timestamp).abs() < 600,
        "webhook-timestamp is in seconds"
    );

    // The delivery records are not part of the job's event stream.
    let events = app.get(&format!("/jobs/{id}/events")).await.text();
    assert!(!events.contains("event: webhook"), "{events}");
    assert!(events.trim_end().ends_with('}'), "{events}");
}

/// The delivery records of job `id` once `done(records)` holds; panics after 30 s.
async fn deliveries_when(
    app: &TestApp,
    id: &str,
    done: impl Fn(&[serde_json::Value]) -> bool,
) -> Vec<serde_json::Value> {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let v = app.get(&format!("/jobs/{id}/webhooks")).await.json();
        let d = v["deliveries"].as_array().unwrap().clone();
        if done(&d) {
            return d;
        }
        assert!(std::time::Instant::now() < deadline, "{v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn a_delivery_cut_short_by_a_stop_goes_on_after_the_restart() {
    let receiver = common::receiver::Receiver::start(usize::MAX);
    let options = || {
        let mut o = with_webhooks(&["127.0.0.1"]);
        o.webhooks.max_attempts = 40;
        o.webhooks.backoff = Duration::from_millis(50);
        o
    };
    let first = TestApp::in_dir(
        tempfile::tempdir().unwrap(),
        options(),
        Arc::new(Script::default()),
    );
    let id = first
        .submit_ok(&webhook_spec(&receiver.url("/hook"), r#"["end"]"#))
        .await;
    first.wait_state(&id, "succeeded").await;
    let failed = deliveries_when(&first, &id, |d| d.len() >= 2).await;
    let dir = first.stop().await;

    // The job is over and its end event undelivered: the next server on the folder sends it.
    receiver.recover();
    let second = TestApp::in_dir(dir, options(), Arc::new(Script::default()));
    let d = deliveries_when(&second, &id, |d| d.iter().any(|x| x["delivered"] == true)).await;
    assert!(d.len() > failed.len(), "{d:?}");
    assert!(
        d.iter().all(|x| x["webhook_id"] == failed[0]["webhook_id"]),
        "{d:?}"
    );
    let numbers: Vec<u64> = d.iter().map(|x| x["attempt"].as_u64().unwrap()).collect();
    assert_eq!(numbers, (1..=d.len() as u64).collect::<Vec<_>>(), "{d:?}");
    let seen = receiver.deliveries();
    let last = seen.last().unwrap();
    assert_eq!(
        (last.answered, last.body["type"].as_str()),
        (204, Some("job.end"))
    );
    assert_eq!(last.id, failed[0]["webhook_id"].as_str().unwrap());
}

#[tokio::test]
async fn a_receiver_that_keeps_failing_gets_a_bounded_number_of_attempts() {
    let receiver = common::receiver::Receiver::start(usize::MAX);
    let app = TestApp::new(with_webhooks(&["127.0.0.1"]));
    let id = app
        .submit_ok(&webhook_spec(&receiver.url("/down"), r#"["end"]"#))
        .await;
    app.wait_state(&id, "succeeded").await;
    let path = format!("/jobs/{id}/webhooks");
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        let v = app.get(&path).await.json();
        let d = v["deliveries"].as_array().unwrap().clone();
        if d.len() == 3 {
            assert!(
                d.iter()
                    .all(|x| x["delivered"] == false && x["status"] == 500),
                "{v}"
            );
            assert!(
                d[2]["retry_in_seconds"].is_null(),
                "the last attempt says so: {v}"
            );
            assert!(d[1]["retry_in_seconds"].as_f64() > d[0]["retry_in_seconds"].as_f64());
            break;
        }
        assert!(d.len() < 3 && std::time::Instant::now() < deadline, "{v}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The receiver saw exactly the recorded attempts (max_attempts is 3).
    assert_eq!(receiver.deliveries().len(), 3);
}
