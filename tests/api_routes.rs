//! Routes in-process (tower `oneshot`) over a real job service with a fake runner: the job life cycle, events, results, limits and recovery.

use crate::common;

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use common::fixtures::{self, Form};
use common::inproc::{self, parse_sse, Options, Script, TestApp};
use material_transfer::service::store::{JobStore, SqliteStore, TransitionUpdate};
use material_transfer::service::JobState;
use serde_json::Value;

const FAST: &str = r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 4}, "preview_every": 2, "seed": 5}"#;

#[tokio::test]
async fn submit_poll_succeed_and_fetch_results() {
    let app = TestApp::new(Options::default());
    let r = app.submit(fixtures::simple_form(FAST)).await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    let job = r.json();
    let id = job["id"].as_str().unwrap();
    assert_eq!(r.headers["location"], format!("/jobs/{id}"));
    assert_eq!(job["spec"]["seed"], 5);
    assert_eq!(job["spec"]["transfer"]["iterations"], 4);
    assert_eq!(
        job["spec"]["light"]["size"], 30.0,
        "light resolved from the default preset"
    );

    let done = app.wait_state(id, "succeeded").await;
    assert_eq!(done["phase"], "done");
    assert_eq!(done["attempts"], 1);
    assert!(done["finished_at"].is_string() && done["started_at"].is_string());
    assert!(done["losses"]["loss"].is_number(), "{done}");
    assert_eq!(done["links"]["result"], format!("/jobs/{id}/result"));
    assert!(done["links"]["cancel"].is_null());

    let result = app.get(&format!("/jobs/{id}/result")).await;
    assert_eq!(result.status, StatusCode::OK);
    let result = result.json();
    let files = result["files"].as_array().unwrap();
    assert_eq!(files.len(), 2);
    assert_eq!(files[0]["url"], format!("/jobs/{id}/files/albedo.png"));
    assert_eq!(result["summary"]["iterations"], 6);

    let png = app.get(&format!("/jobs/{id}/files/albedo.png")).await;
    assert_eq!(png.status, StatusCode::OK);
    assert_eq!(png.headers["content-type"], "image/png");
    assert!(png.body.starts_with(b"\x89PNG"));
    let report = app.get(&format!("/jobs/{id}/files/report.json")).await;
    assert_eq!(report.headers["content-type"], "application/json");
    let preview = app
        .get(&format!("/jobs/{id}/files/previews/transfer_0002.png"))
        .await;
    assert_eq!(
        (
            preview.status,
            preview.headers["content-type"].to_str().unwrap()
        ),
        (StatusCode::OK, "image/png")
    );
    app.get(&format!("/jobs/{id}/files/nope.png"))
        .await
        .expect_error(404, "file_not_found", None);
    app.get(&format!("/jobs/{id}/files/../../jobs.sqlite3"))
        .await
        .expect_error(404, "file_not_found", None);
    app.get(&format!("/jobs/{id}/files/%2e%2e/inputs/target0"))
        .await
        .expect_error(404, "file_not_found", None);

    let zip = app.get(&format!("/jobs/{id}/result.zip")).await;
    assert_eq!(zip.status, StatusCode::OK);
    assert_eq!(zip.headers["content-type"], "application/zip");
    let archive = zip::ZipArchive::new(std::io::Cursor::new(zip.body.to_vec())).unwrap();
    let mut names: Vec<&str> = archive.file_names().collect();
    names.sort();
    assert_eq!(
        names,
        [
            "albedo.png",
            "previews/transfer_0002.png",
            "previews/transfer_0004.png",
            "report.json"
        ]
    );
}

/// Concurrent first downloads of a finished job's ZIP each get the whole archive (they once shared
/// one temporary file: some got 500, some a ZIP that did not open).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_first_downloads_of_the_zip_are_whole_archives() {
    let app = TestApp::new(Options::default());
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "succeeded").await;
    let path = format!("/jobs/{id}/result.zip");
    let replies = futures::future::join_all((0..20).map(|_| app.get(&path))).await;
    for r in replies {
        assert_eq!(r.status, StatusCode::OK, "{}", r.text());
        let archive = zip::ZipArchive::new(std::io::Cursor::new(r.body.to_vec()))
            .expect("every download is a whole ZIP");
        assert_eq!(archive.len(), 4);
    }
}

/// `/ready` needs no key, so it says that a worker is busy but not with which job.
#[tokio::test]
async fn ready_shows_no_job_ids() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    let ready = app.get("/ready").await;
    assert_eq!(
        ready.json()["workers"][0]["status"],
        "busy",
        "{}",
        ready.text()
    );
    assert!(!ready.text().contains(&id), "{}", ready.text());
    app.script.gate.open();
}

#[tokio::test]
async fn results_of_unfinished_or_failed_jobs_are_refused() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    app.get(&format!("/jobs/{id}/result"))
        .await
        .expect_error(409, "job_not_finished", None);
    app.get(&format!("/jobs/{id}/result.zip"))
        .await
        .expect_error(409, "job_not_finished", None);
    *app.script.fail.lock().unwrap() = true;
    app.script.gate.open();
    let failed = app.wait_state(&id, "failed").await;
    assert_eq!(failed["error"]["code"], "engine_error");
    let message = failed["error"]["message"].as_str().unwrap();
    assert!(message.contains("fails as asked"), "{message}");
    // No server path reaches the client: the file is named by its name.
    assert!(message.contains("(reading target0)"), "{message}");
    assert!(
        !message.contains(&app.dir.path().display().to_string()),
        "{message}"
    );
    app.get(&format!("/jobs/{id}/result"))
        .await
        .expect_error(409, "conflict", None);
}

#[tokio::test]
async fn a_panicking_runner_fails_its_job_only() {
    let app = TestApp::new(Options::default());
    *app.script.panic.lock().unwrap() = true;
    let bad = app.submit_ok(FAST).await;
    let failed = app.wait_state(&bad, "failed").await;
    assert_eq!(failed["error"]["code"], "internal_error");
    *app.script.panic.lock().unwrap() = false;
    let good = app.submit_ok(FAST).await;
    app.wait_state(&good, "succeeded").await;
    assert_eq!(
        app.script.factory_calls.load(Ordering::SeqCst),
        2,
        "the worker rebuilt its runner after the panic"
    );
}

#[tokio::test]
async fn cancel_a_running_job() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    let r = app
        .request(Method::POST, &format!("/jobs/{id}/cancel"))
        .await;
    assert_eq!(r.status, StatusCode::OK, "{}", r.text());
    assert_eq!(
        r.json()["state"],
        "canceled",
        "recorded as canceled at once"
    );
    // The runner notices within an iteration.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while app.script.cancels_seen.load(Ordering::SeqCst) == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the runner never saw the cancel"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    app.script.gate.open();
    let job = app.get(&format!("/jobs/{id}")).await.json();
    assert_eq!(job["state"], "canceled");
    assert!(job["finished_at"].is_string());
    // Canceling again is harmless; a finished job cannot be canceled.
    assert_eq!(
        app.request(Method::POST, &format!("/jobs/{id}/cancel"))
            .await
            .status,
        StatusCode::OK
    );
    let events = parse_sse(&app.get(&format!("/jobs/{id}/events")).await.text());
    let last = events.last().unwrap();
    assert_eq!(
        (last.1.as_str(), &last.2["state"]),
        ("end", &Value::from("canceled"))
    );
}

#[tokio::test]
async fn cancel_a_queued_job_and_cancel_a_finished_one() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let first = app.submit_ok(FAST).await;
    app.wait_state(&first, "running").await;
    let second = app.submit_ok(FAST).await;
    let queued = app.get(&format!("/jobs/{second}")).await.json();
    assert_eq!(
        (queued["state"].as_str(), queued["queue_position"].as_u64()),
        (Some("queued"), Some(0))
    );
    assert_eq!(
        app.request(Method::POST, &format!("/jobs/{second}/cancel"))
            .await
            .json()["state"],
        "canceled"
    );
    app.script.gate.open();
    app.wait_state(&first, "succeeded").await;
    assert_eq!(
        app.script.runs.load(Ordering::SeqCst),
        1,
        "the canceled queued job never ran"
    );
    app.request(Method::POST, &format!("/jobs/{first}/cancel"))
        .await
        .expect_error(409, "conflict", None);
    app.request(Method::POST, "/jobs/nope/cancel")
        .await
        .expect_error(404, "job_not_found", None);
}

#[tokio::test]
async fn delete_only_finished_jobs() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    app.request(Method::DELETE, &format!("/jobs/{id}"))
        .await
        .expect_error(409, "job_not_finished", None);
    app.script.gate.open();
    app.wait_state(&id, "succeeded").await;
    let dir = app.service.layout().job_dir(&id);
    assert!(dir.is_dir());
    assert_eq!(
        app.request(Method::DELETE, &format!("/jobs/{id}"))
            .await
            .status,
        StatusCode::NO_CONTENT
    );
    assert!(!dir.exists(), "files removed");
    app.get(&format!("/jobs/{id}"))
        .await
        .expect_error(404, "job_not_found", None);
    app.get(&format!("/jobs/{id}/events"))
        .await
        .expect_error(404, "job_not_found", None);
    app.request(Method::DELETE, &format!("/jobs/{id}"))
        .await
        .expect_error(404, "job_not_found", None);
}

#[tokio::test]
async fn a_canceled_job_is_deleted_only_once_its_runner_stopped() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    *app.script.ignore_cancel.lock().unwrap() = true;
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    assert_eq!(
        app.request(Method::POST, &format!("/jobs/{id}/cancel"))
            .await
            .json()["state"],
        "canceled"
    );
    app.request(Method::DELETE, &format!("/jobs/{id}"))
        .await
        .expect_error(409, "conflict", None);
    app.script.gate.open();
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let r = app.request(Method::DELETE, &format!("/jobs/{id}")).await;
        if r.status == StatusCode::NO_CONTENT {
            break;
        }
        r.expect_error(409, "conflict", None);
        assert!(std::time::Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(!app.service.layout().job_dir(&id).exists());
}

#[tokio::test]
async fn idle_event_streams_send_keep_alives() {
    use http_body_util::BodyExt;
    use tower::ServiceExt;
    let app = TestApp::new(Options::default()); // keep-alive every second
    app.script.gate.close();
    let id = app.submit_ok(FAST).await;
    app.wait_for(&id, |j| j["progress"]["iteration"] == 1).await;
    let resp = app
        .router
        .clone()
        .oneshot(
            Request::get(format!("/jobs/{id}/events"))
                .body(Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    let mut body = resp.into_body();
    let mut text = String::new();
    let found = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(frame)) = body.frame().await {
            if let Some(data) = frame.data_ref() {
                text.push_str(&String::from_utf8_lossy(data));
                if text.lines().any(|l| l.starts_with(':')) {
                    return true;
                }
            }
        }
        false
    })
    .await;
    assert_eq!(found, Ok(true), "no keep-alive comment in {text:?}");
    app.script.gate.open();
}

#[tokio::test]
async fn list_filters_and_paginates() {
    let app = TestApp::new(Options::default());
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(app.submit_ok(FAST).await);
    }
    for id in &ids {
        app.wait_state(id, "succeeded").await;
    }
    let mut seen = Vec::new();
    let mut path = "/jobs?limit=2".to_string();
    loop {
        let page = app.get(&path).await;
        assert_eq!(page.status, StatusCode::OK, "{}", page.text());
        let page = page.json();
        let jobs = page["jobs"].as_array().unwrap();
        assert!(jobs.len() <= 2);
        seen.extend(jobs.iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => path = format!("/jobs?limit=2&cursor={c}"),
            None => break,
        }
    }
    ids.reverse();
    assert_eq!(seen, ids, "newest first, each job once");

    let succeeded = app.get("/jobs?state=succeeded&limit=100").await.json();
    assert_eq!(succeeded["jobs"].as_array().unwrap().len(), 5);
    let queued = app.get("/jobs?state=queued").await.json();
    assert!(queued["jobs"].as_array().unwrap().is_empty());
    app.get("/jobs?state=done")
        .await
        .expect_error(400, "invalid_query", Some("state"));
    app.get("/jobs?state=")
        .await
        .expect_error(400, "invalid_query", Some("state"));
    app.get("/jobs?limit=0")
        .await
        .expect_error(400, "invalid_query", Some("limit"));
    app.get("/jobs?limit=abc")
        .await
        .expect_error(400, "invalid_query", Some("limit"));
    app.get("/jobs?cursor=-3")
        .await
        .expect_error(400, "invalid_query", Some("cursor"));
    app.get("/jobs?page=2")
        .await
        .expect_error(400, "invalid_query", Some("query"));
}

#[tokio::test]
async fn events_replay_after_last_event_id_and_end() {
    let app = TestApp::new(Options::default());
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "succeeded").await;
    let all = app.get(&format!("/jobs/{id}/events")).await;
    assert_eq!(all.headers["content-type"], "text/event-stream");
    let events = parse_sse(&all.text());
    let kinds: Vec<&str> = events.iter().map(|e| e.1.as_str()).collect();
    assert_eq!(kinds.first(), Some(&"state"));
    assert_eq!(kinds.last(), Some(&"end"));
    assert!(
        kinds.contains(&"progress") && kinds.contains(&"preview"),
        "{kinds:?}"
    );
    assert!(events.windows(2).all(|w| w[0].0 < w[1].0), "ids increase");
    for (id_, kind, data) in &events {
        assert_eq!(
            (&data["id"], data["kind"].as_str().unwrap()),
            (&Value::from(*id_), kind.as_str())
        );
        assert_eq!(data["job_id"], id.as_str());
    }
    let states: Vec<&str> = events
        .iter()
        .filter(|e| e.1 == "state")
        .map(|e| e.2["state"].as_str().unwrap())
        .collect();
    assert_eq!(states, ["queued", "running", "succeeded"]);
    let preview = events.iter().find(|e| e.1 == "preview").unwrap();
    assert_eq!(
        preview.2["url"],
        format!("/jobs/{id}/files/{}", preview.2["file"].as_str().unwrap())
    );

    // Replay from the second event on: exactly the rest.
    let after = events[1].0;
    let req = Request::get(format!("/jobs/{id}/events"))
        .header("last-event-id", after.to_string())
        .body(Body::empty())
        .unwrap();
    let rest = parse_sse(&app.send(req).await.text());
    assert_eq!(
        rest.iter().map(|e| e.0).collect::<Vec<_>>(),
        events[2..].iter().map(|e| e.0).collect::<Vec<_>>()
    );
    let rest_q = parse_sse(
        &app.get(&format!("/jobs/{id}/events?after={after}"))
            .await
            .text(),
    );
    assert_eq!(rest_q.len(), rest.len());
    // Past the end: an empty stream that closes.
    let past = events.last().unwrap().0;
    let req = Request::get(format!("/jobs/{id}/events"))
        .header("last-event-id", past.to_string())
        .body(Body::empty())
        .unwrap();
    assert!(parse_sse(&app.send(req).await.text()).is_empty());
    let req = Request::get(format!("/jobs/{id}/events"))
        .header("last-event-id", "x")
        .body(Body::empty())
        .unwrap();
    app.send(req)
        .await
        .expect_error(400, "invalid_header", Some("Last-Event-ID"));
}

#[tokio::test]
async fn events_stream_live_until_the_end() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    *app.script.step.lock().unwrap() = Duration::from_millis(5);
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    let router = app.router.clone();
    let path = format!("/jobs/{id}/events");
    let reader = tokio::spawn(async move {
        use tower::ServiceExt;
        let resp = router
            .oneshot(Request::get(path).body(Body::empty()).unwrap())
            .await
            .unwrap();
        let body = http_body_util::BodyExt::collect(resp.into_body())
            .await
            .unwrap()
            .to_bytes();
        String::from_utf8_lossy(&body).to_string()
    });
    tokio::time::sleep(Duration::from_millis(50)).await;
    app.script.gate.open();
    let text = tokio::time::timeout(Duration::from_secs(20), reader)
        .await
        .expect("the stream ended")
        .unwrap();
    let events = parse_sse(&text);
    assert_eq!(events.last().map(|e| e.1.as_str()), Some("end"), "{text}");
    assert!(events.iter().any(|e| e.1 == "progress"));
}

#[tokio::test]
async fn progress_is_throttled() {
    let app = TestApp::new(Options::default());
    // 2000 iterations as fast as the fake can: far more than 4 progress events per second.
    let id = app.submit_ok(r#"{"projection": {"iterations": 1000}, "transfer": {"iterations": 1000}, "preview_every": 0}"#).await;
    app.wait_state(&id, "succeeded").await;
    let events = parse_sse(&app.get(&format!("/jobs/{id}/events")).await.text());
    let progress = events.iter().filter(|e| e.1 == "progress").count();
    assert!(
        progress < 100,
        "{progress} progress events for 2000 iterations"
    );
    assert!(progress >= 3, "phase boundaries are reported: {progress}");
}

#[tokio::test]
async fn queue_full_gives_429_with_retry_after() {
    let app = TestApp::new(Options {
        queue_capacity: 1,
        ..Options::default()
    });
    app.script.gate.close();
    let running = app.submit_ok(FAST).await;
    app.wait_state(&running, "running").await;
    let waiting = app.submit_ok(FAST).await;
    let r = app.submit(fixtures::simple_form(FAST)).await;
    r.expect_error(429, "queue_full", None);
    assert_eq!(r.headers["retry-after"], "7");
    // Canceling the waiting job frees its place.
    app.request(Method::POST, &format!("/jobs/{waiting}/cancel"))
        .await;
    let third = app.submit_ok(FAST).await;
    app.script.gate.open();
    app.wait_state(&third, "succeeded").await;
}

#[tokio::test]
async fn ready_waits_for_every_runner_and_says_why() {
    let script = Arc::new(Script::default());
    *script.factory_error.lock().unwrap() = Some("onnxruntime library not found".into());
    let app = TestApp::in_dir(tempfile::tempdir().unwrap(), Options::default(), script);
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let body = loop {
        let r = app.get("/ready").await;
        let v = r.json();
        if v["workers"][0]["status"] == "failed" {
            assert_eq!(r.status, StatusCode::SERVICE_UNAVAILABLE);
            break v;
        }
        assert!(std::time::Instant::now() < deadline, "{v}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert!(
        body["reason"]
            .as_str()
            .unwrap()
            .contains("onnxruntime library not found"),
        "{body}"
    );
    assert_eq!(app.get("/health").await.status, StatusCode::OK);

    let ok = TestApp::new(Options::default());
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while ok.get("/ready").await.status != StatusCode::OK {
        assert!(std::time::Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let models = ok.get("/models").await.json();
    assert_eq!(models["models"][0]["name"], "fake");
    assert_eq!(models["models"][0]["graphs"][0]["name"], "generator");
    assert_eq!(
        models["models"][0]["provenance"]["generator"],
        "random init (test)"
    );
}

#[tokio::test]
async fn crash_mid_job_is_resumed_from_the_checkpoint_at_restart() {
    // First life: a job is running (its runner wrote a checkpoint) when the process dies. The
    // kill -9 is simulated by building that state in the data dir with no service running.
    let dir = tempfile::tempdir().unwrap();
    let id = {
        let first = TestApp::in_dir(
            tempfile::tempdir().unwrap(),
            Options::default(),
            Arc::new(Script::default()),
        );
        first.script.gate.close();
        let id = first.submit_ok(FAST).await;
        first
            .wait_for(&id, |j| {
                j["state"] == "running" && j["progress"]["iteration"].as_u64() >= Some(1)
            })
            .await;
        // Copy the data dir as it is at this instant: what a crash leaves behind.
        copy_dir(first.dir.path(), dir.path());
        first.script.gate.open();
        id
    };
    let store = SqliteStore::open(&dir.path().join("jobs.sqlite3")).unwrap();
    let job = store.get(&id).unwrap().unwrap();
    assert_eq!(job.state, JobState::Running);
    drop(store);
    std::fs::write(
        dir.path().join("jobs").join(&id).join("checkpoint.bin"),
        "3",
    )
    .unwrap();

    // Second life.
    let second = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    let done = second.wait_state(&id, "succeeded").await;
    assert_eq!(done["attempts"], 2);
    assert_eq!(*second.script.resumed_from.lock().unwrap(), vec![3]);
    let result = second.get(&format!("/jobs/{id}/result")).await.json();
    assert_eq!(result["summary"]["resumed_from"], 3);
    let events = parse_sse(&second.get(&format!("/jobs/{id}/events")).await.text());
    let states: Vec<&str> = events
        .iter()
        .filter(|e| e.1 == "state")
        .map(|e| e.2["state"].as_str().unwrap())
        .collect();
    assert_eq!(
        states,
        ["queued", "running", "queued", "running", "succeeded"]
    );
    assert!(events.iter().any(|e| e.2["reason"]
        .as_str()
        .is_some_and(|r| r.contains("restarted"))));
}

#[tokio::test]
async fn graceful_shutdown_requeues_and_restart_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().to_path_buf();
    let first = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    first.script.gate.close();
    let id = first.submit_ok(FAST).await;
    let queued_behind = first.submit_ok(FAST).await;
    first
        .wait_for(&id, |j| {
            j["state"] == "running" && j["progress"]["iteration"].as_u64() >= Some(1)
        })
        .await;
    let svc = first.service.clone();
    assert!(
        tokio::task::spawn_blocking(move || svc.shutdown(Duration::from_secs(10)))
            .await
            .unwrap()
    );
    assert_eq!(
        first.get(&format!("/jobs/{id}")).await.json()["state"],
        "queued"
    );
    let TestApp { dir, .. } = first;
    assert_eq!(dir.path(), path);

    let second = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    second.wait_state(&id, "succeeded").await;
    second.wait_state(&queued_behind, "succeeded").await;
    let resumed = second.script.resumed_from.lock().unwrap().clone();
    assert!(resumed[0] >= 1, "resumed from its checkpoint: {resumed:?}");
    assert_eq!(resumed[1], 0);
}

#[tokio::test]
async fn finished_jobs_expire_after_their_ttl() {
    let app = TestApp::new(Options {
        job_ttl: Some(Duration::from_millis(1)),
        ..Options::default()
    });
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "succeeded").await;
    tokio::time::sleep(Duration::from_millis(20)).await;
    let svc = app.service.clone();
    let n = tokio::task::spawn_blocking(move || svc.sweep())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(n, 1);
    app.get(&format!("/jobs/{id}"))
        .await
        .expect_error(404, "job_not_found", None);
    assert!(!app.service.layout().job_dir(&id).exists());
}

#[tokio::test]
async fn store_transitions_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let store = SqliteStore::open(&dir.path().join("db.sqlite3")).unwrap();
    let defaults = material_transfer::job::Defaults::from_manifest(&inproc::manifest()).unwrap();
    let spec = material_transfer::job::spec::resolve(
        &Default::default(),
        &defaults,
        &material_transfer::job::spec::InputSummary {
            num_targets: 1,
            ..Default::default()
        },
        || 1,
    )
    .unwrap();
    store.insert("j1", &spec, None).unwrap();
    assert!(
        store
            .transition("j1", JobState::Succeeded, TransitionUpdate::default())
            .is_err(),
        "queued cannot succeed"
    );
    store
        .transition("j1", JobState::Running, TransitionUpdate::default())
        .unwrap();
    store
        .transition("j1", JobState::Succeeded, TransitionUpdate::default())
        .unwrap();
    assert!(store
        .transition("j1", JobState::Canceled, TransitionUpdate::default())
        .is_err());
    let events = store.events_after("j1", 0, 100).unwrap();
    assert_eq!(
        events.iter().map(|e| e.kind.as_str()).collect::<Vec<_>>(),
        ["state", "state", "state", "end"]
    );
}

#[tokio::test]
async fn unknown_routes_and_methods_answer_json() {
    let app = TestApp::new(Options::default());
    app.get("/nope")
        .await
        .expect_error(404, "route_not_found", None);
    app.request(Method::PUT, "/jobs")
        .await
        .expect_error(405, "method_not_allowed", None);
    app.get("/jobs/does-not-exist")
        .await
        .expect_error(404, "job_not_found", None);
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), &target).unwrap();
        }
    }
}

// Keep `Form` in scope for readers of this file: the bad-input suite builds forms by hand.
#[allow(dead_code)]
fn _form() -> Form {
    Form::new()
}

#[tokio::test]
async fn a_job_whose_failure_cannot_be_stored_still_ends_once_storage_works() {
    let app = TestApp::new(Options::default());
    app.script.gate.close();
    *app.script.fail.lock().unwrap() = true;
    let id = app.submit_ok(FAST).await;
    app.wait_state(&id, "running").await;
    // The disk "fills up" while the job runs: its failure cannot be written.
    app.service.store().set_query_only(true).unwrap();
    app.script.gate.open();
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    // Progress writes fail first; wait until the job's failure itself cannot be recorded.
    let ready = loop {
        let r = app.get("/ready").await;
        if r.status == StatusCode::SERVICE_UNAVAILABLE
            && r.text().contains("outcomes cannot be stored")
        {
            break r.json();
        }
        assert!(
            std::time::Instant::now() < deadline,
            "never unready: {}",
            r.text()
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert!(
        ready["reason"].as_str().unwrap().starts_with("storage:"),
        "{ready}"
    );
    assert_eq!(
        app.get(&format!("/jobs/{id}")).await.json()["state"],
        "running"
    );
    // New jobs are refused while outcomes cannot be stored.
    app.submit(fixtures::simple_form(FAST))
        .await
        .expect_error(503, "storage_unavailable", None);
    // Nor can it be canceled meanwhile: that is a write too.
    app.request(Method::POST, &format!("/jobs/{id}/cancel"))
        .await
        .expect_error(503, "storage_unavailable", None);
    // Storage works again: the job ends, failed with storage_error, and its stream gets `end`.
    app.service.store().set_query_only(false).unwrap();
    let job = app.wait_state(&id, "failed").await;
    assert_eq!(job["error"]["code"], "storage_error", "{job}");
    assert!(
        job["error"]["message"]
            .as_str()
            .unwrap()
            .contains("fake runner fails"),
        "{job}"
    );
    let events = parse_sse(&app.get(&format!("/jobs/{id}/events")).await.text());
    let end = events.last().unwrap();
    assert_eq!(
        (end.1.as_str(), &end.2["state"]),
        ("end", &Value::from("failed"))
    );
    assert_eq!(app.get("/ready").await.status, StatusCode::OK);
    *app.script.fail.lock().unwrap() = false;
    let next = app.submit_ok(FAST).await;
    app.wait_state(&next, "succeeded").await;
}

/// Makes a file immutable (`chattr +i`: refused even to root) until dropped.
struct Immutable(std::path::PathBuf);

impl Immutable {
    fn set(path: &std::path::Path) -> Option<Immutable> {
        let ok = std::process::Command::new("chattr")
            .arg("+i")
            .arg(path)
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Immutable(path.to_path_buf()))
    }
}

impl Drop for Immutable {
    fn drop(&mut self) {
        let _ = std::process::Command::new("chattr")
            .arg("-i")
            .arg(&self.0)
            .status();
    }
}

#[tokio::test]
async fn a_server_on_a_database_it_cannot_write_does_not_start() {
    let dir = tempfile::tempdir().unwrap();
    let first = TestApp::in_dir(dir, Options::default(), Arc::new(Script::default()));
    let id = first.submit_ok(FAST).await;
    first.wait_state(&id, "succeeded").await;
    let dir = first.stop().await;
    let db = dir.path().join("jobs.sqlite3");
    assert!(db.is_file(), "the database is {}", db.display());
    let Some(_guard) = Immutable::set(&db) else {
        // chattr needs root on a file system with attributes (ext4, as in CI).
        assert!(std::env::var_os("CI").is_none(), "chattr +i failed");
        eprintln!("skipped: chattr +i is not possible here");
        return;
    };
    let started =
        material_transfer::service::Backend::embedded(dir.path(), 8).and_then(|backend| {
            material_transfer::service::JobService::start(
                inproc::config(dir.path(), &Options::default()),
                backend,
                inproc::fake_factory(Arc::new(Script::default())),
            )
        });
    let err = match started {
        Ok(_) => panic!("started on a database it cannot write"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("cannot be written"), "{err}");
}

#[tokio::test]
async fn a_replaced_data_folder_refuses_new_jobs_and_says_why() {
    let app = TestApp::new(Options::default());
    let done = app.submit_ok(FAST).await;
    app.wait_state(&done, "succeeded").await;
    // The data folder is deleted (here: moved away) and an empty one appears in its place.
    let root = app.dir.path().to_path_buf();
    let moved = root.with_extension("moved");
    std::fs::rename(&root, &moved).unwrap();
    std::fs::create_dir_all(&root).unwrap();
    let v = app.submit(fixtures::simple_form(FAST)).await.expect_error(
        503,
        "storage_unavailable",
        None,
    );
    assert!(v["message"].as_str().unwrap().contains("restart"), "{v}");
    assert!(
        !v["message"]
            .as_str()
            .unwrap()
            .contains(&root.display().to_string()),
        "{v}"
    );
    let ready = app.get("/ready").await;
    assert_eq!(ready.status, StatusCode::SERVICE_UNAVAILABLE);
    assert!(ready.json()["reason"]
        .as_str()
        .unwrap()
        .contains("since the server started"));
    std::fs::remove_dir_all(&root).unwrap();
    std::fs::rename(&moved, &root).unwrap();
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

async fn as_key(app: &TestApp, key: &str, method: Method, path: &str) -> inproc::Reply {
    app.send(
        Request::builder()
            .method(method)
            .uri(path)
            .header("authorization", format!("Bearer {key}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await
}

#[tokio::test]
async fn api_keys_keep_each_client_to_its_own_jobs() {
    let keys = format!(
        "alice {}\nbob {}\nops {} admin\n",
        sha256_hex("alice-key"),
        sha256_hex("bob-key"),
        sha256_hex("ops-key")
    );
    let app = TestApp::new(keyed(&keys));
    // No key, a wrong key: 401 everywhere but the probes /health and /ready.
    assert_eq!(app.get("/health").await.status, StatusCode::OK);
    assert_ne!(app.get("/ready").await.status, StatusCode::UNAUTHORIZED);
    let r = app.get("/jobs").await;
    r.expect_error(401, "unauthorized", None);
    assert_eq!(r.headers["www-authenticate"], "Bearer");
    app.submit(fixtures::simple_form(FAST))
        .await
        .expect_error(401, "unauthorized", None);
    as_key(&app, "mallory", Method::GET, "/models")
        .await
        .expect_error(401, "unauthorized", None);

    let (ct, body) = fixtures::simple_form(FAST).finish();
    let r = app
        .send(
            Request::post("/jobs")
                .header("content-type", ct)
                .header("x-api-key", "alice-key")
                .body(Body::from(body))
                .unwrap(),
        )
        .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    let id = r.json()["id"].as_str().unwrap().to_string();
    let job = format!("/jobs/{id}");
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while as_key(&app, "alice-key", Method::GET, &job).await.json()["state"] != "succeeded" {
        assert!(std::time::Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Bob cannot see, stream, download, cancel or delete it: it does not exist for him.
    for (m, p) in [
        (Method::GET, job.clone()),
        (Method::GET, format!("{job}/events")),
        (Method::GET, format!("{job}/result")),
        (Method::GET, format!("{job}/result.zip")),
        (Method::GET, format!("{job}/files/albedo.png")),
        (Method::POST, format!("{job}/cancel")),
        (Method::DELETE, job.clone()),
    ] {
        as_key(&app, "bob-key", m.clone(), &p)
            .await
            .expect_error(404, "job_not_found", None);
    }
    let bobs = as_key(&app, "bob-key", Method::GET, "/jobs").await.json();
    assert_eq!(bobs["jobs"].as_array().unwrap().len(), 0, "{bobs}");
    let alices = as_key(&app, "alice-key", Method::GET, "/jobs").await.json();
    assert_eq!(alices["jobs"][0]["id"], id.as_str());
    let all = as_key(&app, "ops-key", Method::GET, "/jobs").await.json();
    assert_eq!(all["jobs"].as_array().unwrap().len(), 1);
    assert_eq!(
        as_key(&app, "ops-key", Method::GET, &format!("{job}/result"))
            .await
            .status,
        StatusCode::OK
    );
    assert_eq!(
        as_key(&app, "alice-key", Method::DELETE, &job).await.status,
        StatusCode::NO_CONTENT
    );
}

#[tokio::test]
async fn foreign_origins_and_hosts_are_refused() {
    let app = TestApp::new(Options {
        access: material_transfer::api::Access {
            allowed_origins: vec!["https://app.example".into()],
            allowed_hosts: Some(material_transfer::api::Access::loopback_hosts()),
            ..Default::default()
        },
        ..Options::default()
    });
    let get = |origin: Option<&str>, host: &str| {
        let mut r = Request::get("/jobs").header("host", host);
        if let Some(o) = origin {
            r = r.header("origin", o);
        }
        r.body(Body::empty()).unwrap()
    };
    assert_eq!(
        app.send(get(None, "127.0.0.1:8080")).await.status,
        StatusCode::OK
    );
    assert_eq!(
        app.send(get(None, "localhost")).await.status,
        StatusCode::OK
    );
    // DNS rebinding: a page of evil.example resolved to 127.0.0.1.
    app.send(get(None, "evil.example:8080"))
        .await
        .expect_error(421, "host_not_allowed", None);
    app.send(get(Some("https://evil.example"), "127.0.0.1:8080"))
        .await
        .expect_error(403, "origin_not_allowed", None);
    // The server's own pages and the allowed origin pass; only the latter gets CORS headers.
    let same = app
        .send(get(Some("http://127.0.0.1:8080"), "127.0.0.1:8080"))
        .await;
    assert_eq!(same.status, StatusCode::OK);
    assert!(!same.headers.contains_key("access-control-allow-origin"));
    let cors = app
        .send(get(Some("https://app.example"), "localhost:8080"))
        .await;
    assert_eq!(cors.status, StatusCode::OK);
    assert_eq!(
        cors.headers["access-control-allow-origin"],
        "https://app.example"
    );
    let preflight = app
        .send(
            Request::builder()
                .method(Method::OPTIONS)
                .uri("/jobs")
                .header("host", "localhost:8080")
                .header("origin", "https://app.example")
                .header("access-control-request-method", "POST")
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(preflight.status, StatusCode::NO_CONTENT);
    assert!(preflight.headers["access-control-allow-headers"]
        .to_str()
        .unwrap()
        .contains("authorization"));
}

#[tokio::test]
async fn echoed_names_are_cut_short() {
    let app = TestApp::new(Options::default());
    let long = "x".repeat(5000);
    let v = app
        .get(&format!("/jobs/{long}"))
        .await
        .expect_error(404, "job_not_found", None);
    assert!(v["message"].as_str().unwrap().len() < 200, "{v}");
    let v = app
        .get(&format!("/{long}"))
        .await
        .expect_error(404, "route_not_found", None);
    assert!(v["message"].as_str().unwrap().len() < 200, "{v}");
    let v = app
        .submit(fixtures::simple_form(FAST).file(&long, "x.png", &fixtures::png_rgb(4, 4)))
        .await
        .expect_error(422, "unknown_field", None);
    assert!(v["field"].as_str().unwrap().len() <= 70, "{v}");
    assert!(v["message"].as_str().unwrap().len() < 400, "{v}");
}

#[tokio::test]
async fn the_page_is_served_without_a_key_with_its_types_and_csp() {
    let app = TestApp::new(keyed(&format!("alice {}\n", sha256_hex("alice-key"))));
    for (path, media_type, needle) in [
        (
            "/",
            "text/html; charset=utf-8",
            "<title>material-transfer</title>",
        ),
        (
            "/ui/app.js",
            "text/javascript; charset=utf-8",
            "function submit()",
        ),
        (
            "/ui/render.js",
            "text/javascript; charset=utf-8",
            "MTRender",
        ),
        ("/ui/app.css", "text/css; charset=utf-8", ".panel"),
    ] {
        let r = app.get(path).await;
        assert_eq!(r.status, StatusCode::OK, "{path}");
        assert_eq!(r.headers["content-type"], media_type, "{path}");
        assert!(r.text().contains(needle), "{path}");
        let csp = r.headers["content-security-policy"].to_str().unwrap();
        assert!(
            csp.starts_with("default-src 'none'; script-src 'self';"),
            "{csp}"
        );
        assert_eq!(r.headers["x-content-type-options"], "nosniff");
    }
    // Only the page is public; the API behind it still needs the key, and so do other paths
    // under /ui/.
    app.get("/models")
        .await
        .expect_error(401, "unauthorized", None);
    app.get("/ui/other.js")
        .await
        .expect_error(401, "unauthorized", None);
    assert_eq!(
        as_key(&app, "alice-key", Method::GET, "/ui/other.js")
            .await
            .status,
        StatusCode::NOT_FOUND
    );
    // The page loads nothing from elsewhere: every src and href is this server's.
    let html = app.get("/").await.text();
    for attr in ["src=\"", "href=\""] {
        for part in html.split(attr).skip(1) {
            let url = part.split('"').next().unwrap();
            assert!(
                url.starts_with('/') || url.starts_with('#') || url.starts_with("data:"),
                "{attr}{url}"
            );
        }
    }
}
