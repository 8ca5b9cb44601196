//! The real binary under a hostile but realistic client: slow and idle connections, a flood over the connection limit, ambiguous framing, header bombs, a deleted data folder and API keys.

use crate::common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};

use common::fixtures::{jpeg, jpeg_declaring};
use common::{tiny_bundle, Server};

const LONG: Duration = Duration::from_secs(300);

fn write(dir: &Path, name: &str, bytes: &[u8]) -> String {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p.display().to_string()
}

fn submit(server: &Server, spec: &str, target: &str, extra: &[&str]) -> common::Curl {
    let spec = format!("spec={spec}");
    let target = format!("target=@{target}");
    let mut args = vec!["-X", "POST", "-F", &spec, "-F", &target];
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

/// Peak resident memory of a process (VmHWM), in bytes.
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    /// Sends half a request head, then nothing.
    HalfHeader,
    /// One complete request, then keeps the connection idle.
    Idle,
    /// A complete head announcing a large upload, then one byte per second.
    SlowBody,
}

struct Slow {
    kind: Kind,
    stream: TcpStream,
    opened: Instant,
    last_byte: Instant,
}

impl Slow {
    fn open(addr: &str, kind: Kind) -> std::io::Result<Slow> {
        let mut stream = TcpStream::connect(addr)?;
        match kind {
            Kind::HalfHeader => stream.write_all(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty")?,
            Kind::Idle => {
                stream.write_all(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")?;
                stream.set_read_timeout(Some(Duration::from_secs(10)))?;
                let mut buf = [0u8; 512];
                let n = stream.read(&mut buf)?;
                assert!(buf[..n].starts_with(b"HTTP/1.1 200"), "{}", String::from_utf8_lossy(&buf[..n]));
            }
            Kind::SlowBody => stream.write_all(
                b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: 1000000\r\n\r\n--b\r\n",
            )?,
        }
        stream.set_nonblocking(true)?;
        let now = Instant::now();
        Ok(Slow {
            kind,
            stream,
            opened: now,
            last_byte: now,
        })
    }

    /// `Some(what the server sent)` once the server closed the connection (or answered).
    fn closed(&mut self) -> Option<String> {
        let mut buf = [0u8; 2048];
        match self.stream.read(&mut buf) {
            Ok(0) => Some(String::new()),
            Ok(n) => Some(String::from_utf8_lossy(&buf[..n]).to_string()),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if self.kind == Kind::SlowBody && self.last_byte.elapsed() >= Duration::from_secs(1)
                {
                    self.last_byte = Instant::now();
                    if self.stream.write_all(b"x").is_err() {
                        return Some(String::new());
                    }
                }
                None
            }
            Err(_) => Some(String::new()),
        }
    }
}

#[test]
fn slow_and_idle_connections_are_cut_and_a_running_job_is_unaffected() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(
        &bundle,
        &[
            "--header-read-timeout-secs",
            "2",
            "--idle-timeout-secs",
            "3",
            "--min-body-rate",
            "1000",
            "--body-grace-secs",
            "2",
            "--max-connections",
            "200",
        ],
    );
    let dir = server.scratch().to_path_buf();
    let target = write(&dir, "t.jpg", &jpeg(32, 32));
    let spec = r#"{"projection": {"iterations": 150}, "transfer": {"iterations": 450}, "refine": null, "seed": 3}"#;
    // The same job without attackers, for comparison.
    let quiet = Instant::now();
    let r = submit(&server, spec, &target, &[]);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let baseline = wait_terminal(&server, r.json()["id"].as_str().unwrap());
    assert_eq!(baseline["state"], "succeeded", "{baseline}");
    let quiet = quiet.elapsed();

    let r = submit(&server, spec, &target, &[]);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let started = Instant::now();

    // 30 sockets of each kind, re-opened as the server closes them, until the job ends.
    let addr = server.addr();
    let kinds = [Kind::HalfHeader, Kind::Idle, Kind::SlowBody];
    let mut held: Vec<Slow> = Vec::new();
    for k in kinds {
        for _ in 0..30 {
            held.push(Slow::open(&addr, k).unwrap());
        }
    }
    let mut lifetimes: Vec<(Kind, Duration)> = Vec::new();
    let mut answers_408 = 0;
    let deadline = Instant::now() + LONG;
    let mut last_poll = Instant::now();
    let job = loop {
        let mut i = 0;
        while i < held.len() {
            if let Some(answer) = held[i].closed() {
                let s = held.swap_remove(i);
                lifetimes.push((s.kind, s.opened.elapsed()));
                if s.kind == Kind::SlowBody && answer.starts_with("HTTP/1.1 408") {
                    assert!(answer.contains(r#""code":"request_timeout""#), "{answer}");
                    answers_408 += 1;
                }
                // The attacker comes back at once.
                if let Ok(again) = Slow::open(&addr, s.kind) {
                    held.push(again);
                }
            } else {
                i += 1;
            }
        }
        if last_poll.elapsed() > Duration::from_millis(500) {
            last_poll = Instant::now();
            let v = server.curl(&[], &format!("/jobs/{id}")).json();
            if matches!(
                v["state"].as_str(),
                Some("succeeded" | "failed" | "canceled")
            ) {
                break v;
            }
        }
        assert!(Instant::now() < deadline, "the job did not finish");
        std::thread::sleep(Duration::from_millis(50));
    };
    let at_finish = held.len();
    assert_eq!(job["state"], "succeeded", "{job}\n{}", server.log());
    for k in kinds {
        let l: Vec<Duration> = lifetimes
            .iter()
            .filter(|(kk, _)| *kk == k)
            .map(|(_, d)| *d)
            .collect();
        let longest = l.iter().max().copied().unwrap_or_default();
        eprintln!(
            "{k:?}: {} closed by the server, longest held {:.1} s",
            l.len(),
            longest.as_secs_f64()
        );
        // Timeout + a 250 ms watchdog tick + a loaded machine's slack.
        let bound = match k {
            Kind::HalfHeader => 2.0,
            Kind::Idle => 3.0,
            Kind::SlowBody => 2.0 + 2.0,
        } + 4.0;
        assert!(longest.as_secs_f64() < bound, "{k:?} held {longest:?}");
    }
    eprintln!(
        "job finished after {:.1} s (alone: {:.1} s) while {at_finish} slow sockets were held; {} closed by the server; {answers_408} slow bodies answered 408",
        started.elapsed().as_secs_f64(),
        quiet.as_secs_f64(),
        lifetimes.len()
    );
    // Slack for a shared machine; a job starved of its worker would take many times longer.
    assert!(
        started.elapsed() < quiet * 3 + Duration::from_secs(10),
        "{:?} vs {quiet:?}",
        started.elapsed()
    );
    assert!(lifetimes.iter().any(|(k, _)| *k == Kind::HalfHeader));
    assert!(lifetimes.iter().any(|(k, _)| *k == Kind::Idle));
    assert!(
        answers_408 > 0,
        "slow bodies are answered 408 request_timeout"
    );
    drop(held);
    // The server still answers normally.
    assert_eq!(server.curl(&[], "/health").status, 200);
}

#[test]
fn ambiguous_framing_is_refused_and_header_bombs_stay_cheap() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let addr = server.addr();

    // Transfer-Encoding and Content-Length together: 400 in JSON, whatever their order.
    for head in [
        "POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nTransfer-Encoding: chunked\r\nContent-Length: 5\r\n\r\n0\r\n\r\n",
        "POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n",
    ] {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(head.as_bytes()).unwrap();
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with("HTTP/1.1 400"), "{text}");
        assert!(text.contains(r#""code":"invalid_request""#), "{text}");
    }

    // The same request pipelined behind an ordinary one on the connection: refused too (it
    // once reached the router).
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(
        b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n\
          POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n",
    )
    .unwrap();
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    let second = &text[text[1..].find("HTTP/1.1 ").map_or(0, |i| i + 1)..];
    assert!(second.starts_with("HTTP/1.1 400"), "{text}");
    assert!(second.contains("ambiguous"), "{text}");

    // Two Host headers: which one a proxy routed by is in doubt (hyper kept the first).
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nHost: example.com\r\n\r\n")
        .unwrap();
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf);
    assert!(text.starts_with("HTTP/1.1 400"), "{text}");
    assert!(text.contains("more than one Host header"), "{text}");

    // Requests hyper cannot parse get its status with the usual JSON body too.
    let huge = format!(
        "GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: {}\r\n\r\n",
        "a".repeat(600_000)
    );
    for (raw, status) in [
        (
            "GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: abc\r\n\r\n".to_string(),
            "400",
        ),
        ("NOT-HTTP\r\n\r\n".to_string(), "400"),
        (huge, "431"),
    ] {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let _ = s.write_all(raw.as_bytes());
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with(&format!("HTTP/1.1 {status}")), "{text}");
        assert!(text.contains("content-type: application/json"), "{text}");
        assert!(text.contains(r#""code":"invalid_request""#), "{text}");
    }
    // And a normal request on a kept-alive connection is left alone.
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(b"GET /nope HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\nGET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n").unwrap();
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf);
    assert!(
        text.contains("route_not_found") && text.contains(r#"{"status":"ok"}"#),
        "{text}"
    );

    // A 1 KB JPEG claiming 8000x8000: refused from its header with the default limits.
    let dir = server.scratch().to_path_buf();
    let target = write(&dir, "t.jpg", &jpeg(32, 32));
    let bomb = write(&dir, "bomb.jpg", &jpeg_declaring(8000, 8000));
    let pid = server.pid().unwrap();
    // Let the worker load the bundle first, so its sessions are not counted below.
    server.poll_json("/ready", LONG, |v| v["ready"] == true);
    let before = peak_rss(pid);
    let bomb_part = format!("albedo=@{bomb}");
    let v =
        submit(&server, "{}", &target, &["-F", &bomb_part]).expect_error(413, "image_too_large");
    assert_eq!(v["field"], "albedo");

    // An image just within the limit (4096x4096, 48 MiB of 8-bit samples, ~50 KB as a PNG):
    // accepted, decoded straight to the bundle's working size, at a bounded peak.
    let big = image::RgbImage::from_pixel(4096, 4096, image::Rgb([90, 60, 40]));
    let big_path = dir.join("big.png");
    big.save(&big_path).unwrap();
    eprintln!(
        "4096x4096 PNG: {} bytes",
        std::fs::metadata(&big_path).unwrap().len()
    );
    let spec =
        r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 2}, "refine": null}"#;
    let r = submit(&server, spec, &big_path.display().to_string(), &[]);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let job = wait_terminal(&server, r.json()["id"].as_str().unwrap());
    assert_eq!(job["state"], "succeeded", "{job}");
    let after = peak_rss(pid);
    let grew = after.saturating_sub(before) as f64 / (1 << 20) as f64;
    eprintln!(
        "peak RSS before {:.0} MiB, after the bomb and the 4096x4096 job {:.0} MiB (+{grew:.0} MiB)",
        before as f64 / (1 << 20) as f64,
        after as f64 / (1 << 20) as f64
    );
    // Full size in f32 would be 192 MiB per copy (intake, then the worker).
    assert!(grew < 150.0, "peak grew by {grew:.0} MiB");
}

#[test]
fn a_deleted_data_folder_stops_new_jobs_and_keys_guard_the_rest() {
    let Some(bundle) = tiny_bundle() else { return };
    let keys_dir = tempfile::tempdir().unwrap();
    let key = "s3cret-key-of-alice";
    let hash = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(key.as_bytes()))
    };
    let key_file = keys_dir.path().join("keys");
    std::fs::write(&key_file, format!("# name sha256 [admin]\nalice {hash}\n")).unwrap();
    let server = Server::start(
        &bundle,
        &[
            "--api-keys",
            key_file.to_str().unwrap(),
            "--storage-check-secs",
            "1",
        ],
    );
    let dir = server.scratch().to_path_buf();
    let target = write(&dir, "t.jpg", &jpeg(32, 32));
    let auth = format!("Authorization: Bearer {key}");
    assert_eq!(server.curl(&[], "/health").status, 200);
    server.curl(&[], "/jobs").expect_error(401, "unauthorized");
    // Bound to loopback: another Host is a DNS-rebinding page; a foreign Origin is refused.
    server
        .curl(&["-H", "Host: rebind.example"], "/health")
        .expect_error(421, "host_not_allowed");
    server
        .curl(
            &["-H", &auth, "-H", "Origin: https://evil.example"],
            "/jobs",
        )
        .expect_error(403, "origin_not_allowed");
    let r = submit(
        &server,
        r#"{"transfer": {"iterations": 2}, "projection": {"iterations": 2}, "refine": null}"#,
        &target,
        &["-H", &auth],
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let with_key = |path: &str, done: &dyn Fn(&common::Curl) -> bool| {
        let deadline = Instant::now() + LONG;
        loop {
            let r = server.curl(&["-H", &auth], path);
            if done(&r) {
                return r;
            }
            assert!(
                Instant::now() < deadline,
                "{path}: {}",
                String::from_utf8_lossy(&r.body)
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    };
    with_key(&format!("/jobs/{id}"), &|r| {
        r.json()["state"] == "succeeded"
    });

    // The data folder goes away under the running server: /ready says so within the check
    // interval, and new jobs are refused instead of being acknowledged and lost.
    std::fs::remove_dir_all(&server.data_dir).unwrap();
    let ready = with_key("/ready", &|r| r.status == 503);
    let reason = ready.json()["reason"].as_str().unwrap().to_string();
    assert!(reason.contains("deleted"), "{reason}");
    let r = submit(&server, "{}", &target, &["-H", &auth]);
    let v = r.expect_error(503, "storage_unavailable");
    assert!(
        !v["message"]
            .as_str()
            .unwrap()
            .contains(&server.data_dir.display().to_string()),
        "{v}"
    );
    // The key itself never reaches the log.
    assert!(!server.log().contains(key), "{}", server.log());
}

/// `chattr -R +i` on a folder while it lives; `-i` again when dropped (also on a failed assert,
/// or the temporary folder could never be removed).
struct Immutable<'a>(&'a Path);

impl<'a> Immutable<'a> {
    fn set(dir: &'a Path) -> Option<Immutable<'a>> {
        let ok = std::process::Command::new("chattr")
            .arg("-R")
            .arg("+i")
            .arg(dir)
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            eprintln!("skipping: chattr +i does not work here (needs root on ext4 or similar)");
            let _ = std::process::Command::new("chattr")
                .arg("-R")
                .arg("-i")
                .arg(dir)
                .status();
            return None;
        }
        Some(Immutable(dir))
    }
}

impl Drop for Immutable<'_> {
    fn drop(&mut self) {
        let _ = std::process::Command::new("chattr")
            .arg("-R")
            .arg("-i")
            .arg(self.0)
            .status();
    }
}

#[test]
fn a_job_ends_failed_with_storage_error_when_the_data_folder_turns_immutable() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let dir = server.scratch().to_path_buf();
    let target = write(&dir, "t.jpg", &jpeg(32, 32));
    let spec =
        r#"{"projection": {"iterations": 3000}, "transfer": {"iterations": 3000}, "refine": null}"#;
    let r = submit(&server, spec, &target, &[]);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    server.poll_json(&format!("/jobs/{id}"), LONG, |v| {
        v["progress"]["iteration"].as_u64() > Some(10)
    });

    let Some(lock) = Immutable::set(&server.data_dir) else {
        return;
    };
    // The job can no longer checkpoint, nor record that it failed: the server says so.
    // (Progress writes fail first; wait for the job's own failure to be unrecordable.)
    let ready = server.poll_json("/ready", Duration::from_secs(60), |v| {
        v["ready"] == false
            && v["reason"]
                .as_str()
                .is_some_and(|r| r.contains("outcomes cannot be stored"))
    });
    assert!(
        ready["reason"].as_str().unwrap().starts_with("storage:"),
        "{ready}"
    );
    assert_eq!(
        server.curl(&[], &format!("/jobs/{id}")).json()["state"],
        "running"
    );
    submit(&server, "{}", &target, &[]).expect_error(503, "storage_unavailable");

    // Writable again: the job ends at once, failed with storage_error, and its stream ends.
    drop(lock);
    let job = wait_terminal(&server, &id);
    assert_eq!(job["state"], "failed", "{job}");
    assert_eq!(job["error"]["code"], "storage_error", "{job}");
    let message = job["error"]["message"].as_str().unwrap();
    eprintln!("/ready said: {}\nthe job: {message}", ready["reason"]);
    assert!(
        !message.contains(&server.data_dir.display().to_string()),
        "{message}"
    );
    let events = server.curl(&["-N"], &format!("/jobs/{id}/events"));
    let text = String::from_utf8_lossy(&events.body);
    assert!(
        text.trim_end()
            .rsplit("\n\n")
            .next()
            .unwrap()
            .contains("event: end"),
        "{text}"
    );
    server.poll_json("/ready", Duration::from_secs(30), |v| v["ready"] == true);
}

#[test]
fn connections_over_the_limit_get_a_json_503() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &["--max-connections", "5"]);
    let addr = server.addr();
    // Five connections that hold their place (half a head, within the 10 s header timeout).
    let held: Vec<Slow> = (0..5)
        .map(|_| Slow::open(&addr, Kind::HalfHeader).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    for _ in 0..5 {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with("HTTP/1.1 503"), "{text}");
        assert!(text.contains("retry-after: 5"), "{text}");
        assert!(text.contains(r#""code":"too_many_connections""#), "{text}");
    }
    // Places free up as connections close.
    drop(held);
    server.poll_json("/health", Duration::from_secs(30), |v| v["status"] == "ok");
}

/// A client speaking HTTP/2 with prior knowledge gets an HTTP/1.1 answer it can read, in the JSON
/// every error has (the preface once got a closed connection); other versions get a JSON 400.
#[test]
fn http2_prior_knowledge_gets_a_json_505() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let addr = server.addr();
    for raw in [
        // The whole preface, then a SETTINGS frame, as `curl --http2-prior-knowledge` sends it.
        b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00".as_slice(),
        b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n",
    ] {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(raw).unwrap();
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        let sent = String::from_utf8_lossy(raw);
        assert!(
            text.starts_with("HTTP/1.1 505 HTTP Version Not Supported\r\n"),
            "{sent:?} -> {text:?}"
        );
        assert!(text.contains("content-type: application/json"), "{text}");
        assert!(text.contains("connection: close"), "{text}");
        let body: serde_json::Value =
            serde_json::from_str(&text[text.find("\r\n\r\n").unwrap() + 4..]).unwrap();
        assert_eq!(body["code"], "http_version_not_supported", "{text}");
        assert!(
            body["message"].as_str().unwrap().contains("HTTP/1.1"),
            "{text}"
        );
    }
    for raw in [
        "GET /health HTTP/1.2\r\nHost: 127.0.0.1\r\n\r\n",
        "GET /health HTTP/2.0\r\nHost: 127.0.0.1\r\n\r\n",
    ] {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(raw.as_bytes()).unwrap();
        let mut buf = Vec::new();
        let _ = s.read_to_end(&mut buf);
        let text = String::from_utf8_lossy(&buf);
        assert!(text.starts_with("HTTP/1.1 400"), "{raw:?} -> {text:?}");
        assert!(text.contains(r#""code":"invalid_request""#), "{text}");
    }
    // The server goes on serving HTTP/1.1.
    server.poll_json("/health", Duration::from_secs(10), |v| v["status"] == "ok");
}

/// SIGHUP reads the key file again (it once ended the server without a log line): a new key works,
/// a removed one stops, and the server goes on.
#[test]
fn sighup_reloads_the_api_keys() {
    let Some(bundle) = tiny_bundle() else { return };
    let keys_dir = tempfile::tempdir().unwrap();
    let hash = |key: &str| {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(key.as_bytes()))
    };
    let key_file = keys_dir.path().join("keys");
    std::fs::write(&key_file, format!("alice {}\n", hash("key-of-alice"))).unwrap();
    let server = Server::start(&bundle, &["--api-keys", key_file.to_str().unwrap()]);
    let status = |key: &str| {
        server
            .curl(&["-H", &format!("Authorization: Bearer {key}")], "/jobs")
            .status
    };
    assert_eq!((status("key-of-alice"), status("key-of-bob")), (200, 401));
    std::fs::write(&key_file, format!("bob {}\n", hash("key-of-bob"))).unwrap();
    let hup = std::process::Command::new("kill")
        .args(["-HUP", &server.pid().unwrap().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    let deadline = Instant::now() + Duration::from_secs(20);
    while status("key-of-bob") != 200 {
        assert!(
            Instant::now() < deadline,
            "bob's key never worked: {}",
            server.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(status("key-of-alice"), 401, "a removed key stops");
    assert_eq!(server.curl(&[], "/health").status, 200);
    assert!(
        server.log().contains("API keys reloaded"),
        "{}",
        server.log()
    );
}

/// With every connection slot held by uploads trickling in (above --min-body-rate, so none times
/// out), a new connection takes the slot of the slowest: that upload is answered 408 and `/health`
/// is answered. It once got 503 `too_many_connections`, so a liveness probe restarted the pod.
#[test]
fn the_slowest_upload_gives_way_when_every_slot_is_taken() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(
        &bundle,
        &["--max-connections", "4", "--body-grace-secs", "1"],
    );
    let addr = server.addr();
    let stop = Arc::new(AtomicBool::new(false));
    let uploads: Vec<_> = (0..4)
        .map(|i| {
            let (addr, stop) = (addr.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut s = TcpStream::connect(&addr).unwrap();
                s.write_all(b"POST /jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=x\r\nContent-Length: 1000000\r\n\r\n--x\r\nContent-Disposition: form-data; name=\"target\"; filename=\"t.jpg\"\r\n\r\n")
                    .unwrap();
                s.set_read_timeout(Some(Duration::from_millis(1))).unwrap();
                let mut answer = Vec::new();
                // 1.5 to 3 KB/s, the first the slowest.
                let chunk = vec![b'a'; 150 + 50 * i];
                while !stop.load(Ordering::Relaxed) && answer.is_empty() {
                    if s.write_all(&chunk).is_err() {
                        break;
                    }
                    let mut buf = [0u8; 4096];
                    if let Ok(n) = s.read(&mut buf) {
                        answer.extend_from_slice(&buf[..n]);
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
                s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
                let _ = s.read_to_end(&mut answer);
                String::from_utf8_lossy(&answer).to_string()
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(2500));
    let health = server.curl(&[], "/health");
    stop.store(true, Ordering::Relaxed);
    let answers: Vec<String> = uploads.into_iter().map(|t| t.join().unwrap()).collect();
    assert_eq!(
        health.status,
        200,
        "{}",
        String::from_utf8_lossy(&health.body)
    );
    let shed: Vec<&String> = answers
        .iter()
        .filter(|a| a.starts_with("HTTP/1.1 408") && a.contains("was the slowest"))
        .collect();
    assert_eq!(shed.len(), 1, "{answers:#?}");
    assert!(
        server.log().contains("shed the slowest upload"),
        "{}",
        server.log()
    );
}
