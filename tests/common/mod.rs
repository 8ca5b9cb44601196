//! Test harness: start the real binary on port 0 with a temporary data dir and talk to it with
//! the real `curl`; plus fixtures (images, multipart bodies) and an in-process app with a fake
//! runner (`inproc`).
#![allow(dead_code)]

pub mod fixtures;
pub mod inproc;
pub mod pg;
pub mod receiver;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The tiny bundle the end-to-end tests run with, or `None` (with a message) when it has not
/// been built yet: those tests then pass as skipped.
pub fn tiny_bundle() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/bundles/tiny");
    if dir.join("manifest.json").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "skipping: {} has no manifest.json yet (build it with `make bundles`)",
            dir.display()
        );
        None
    }
}

/// A running `material-transfer serve`. Killed when dropped.
pub struct Server {
    child: Option<Child>,
    /// `http://127.0.0.1:PORT`
    pub base: String,
    pub data_dir: PathBuf,
    pub bundle: PathBuf,
    /// Holds the data dir (unless the caller gave one), curl scratch files and the server log.
    scratch: tempfile::TempDir,
    log: PathBuf,
    curls: std::cell::Cell<u32>,
}

impl Server {
    /// Start on a fresh temporary data dir with the given extra flags.
    pub fn start(bundle: &Path, extra: &[&str]) -> Server {
        let scratch = tempfile::tempdir().expect("temp dir");
        let data = scratch.path().join("data");
        Server::spawn(bundle, &data, extra, scratch)
    }

    /// Start on an existing data dir (to test restarts).
    pub fn start_in(bundle: &Path, data_dir: &Path, extra: &[&str]) -> Server {
        Server::spawn(
            bundle,
            data_dir,
            extra,
            tempfile::tempdir().expect("temp dir"),
        )
    }

    fn spawn(bundle: &Path, data_dir: &Path, extra: &[&str], scratch: tempfile::TempDir) -> Server {
        let log = scratch
            .path()
            .join(format!("server-{}.log", std::process::id()));
        let log_file = std::fs::File::create(&log).expect("log file");
        let mut child = Command::new(env!("CARGO_BIN_EXE_material-transfer"))
            .arg("serve")
            .arg("--bundle")
            .arg(bundle)
            .arg("--data-dir")
            .arg(data_dir)
            .args([
                "--bind",
                "127.0.0.1:0",
                "--workers",
                "1",
                "--intra-threads",
                "1",
            ])
            .args(extra)
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(log_file)
            .spawn()
            .expect("starting material-transfer");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if let Some(addr) = line.strip_prefix("listening on ") {
                    let _ = tx.send(addr.trim().to_string());
                }
            }
        });
        let deadline = Instant::now() + Duration::from_secs(120);
        let base = loop {
            if let Ok(addr) = rx.recv_timeout(Duration::from_millis(100)) {
                break addr;
            }
            if let Ok(Some(status)) = child.try_wait() {
                panic!(
                    "the server exited ({status}) before listening:\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                );
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                panic!(
                    "the server did not print `listening on` in time:\n{}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                );
            }
        };
        Server {
            child: Some(child),
            base,
            data_dir: data_dir.to_path_buf(),
            bundle: bundle.to_path_buf(),
            scratch,
            log,
            curls: std::cell::Cell::new(0),
        }
    }

    /// The server's process id (while it runs).
    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// `host:port` of the server.
    pub fn addr(&self) -> String {
        self.base.trim_start_matches("http://").to_string()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// What the server wrote to stderr so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// A scratch directory for fixtures.
    pub fn scratch(&self) -> &Path {
        self.scratch.path()
    }

    /// Run `curl <args> <base><path>` and capture status, headers and body. `args` are what a
    /// user would type (`-X POST`, `-F spec=@spec.json`, `-H ...`).
    pub fn curl(&self, args: &[&str], path: &str) -> Curl {
        let n = self.curls.get();
        self.curls.set(n + 1);
        let body_file = self.scratch.path().join(format!("curl-{n}.body"));
        let header_file = self.scratch.path().join(format!("curl-{n}.headers"));
        let out = Command::new("curl")
            .args(["-sS", "--max-time", "60", "-o"])
            .arg(&body_file)
            .arg("-D")
            .arg(&header_file)
            .args(["-w", "%{http_code}"])
            .args(args)
            .arg(self.url(path))
            .output()
            .expect("running curl (is it installed?)");
        let status = String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse()
            .unwrap_or(0);
        let headers = std::fs::read_to_string(&header_file).unwrap_or_default();
        let headers = headers
            .lines()
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
            .collect();
        Curl {
            status,
            headers,
            body: std::fs::read(&body_file).unwrap_or_default(),
            stderr: String::from_utf8_lossy(&out.stderr).to_string(),
        }
    }

    /// Poll `GET path` until `done(json)` or the deadline; returns the last JSON.
    pub fn poll_json(
        &self,
        path: &str,
        timeout: Duration,
        done: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let deadline = Instant::now() + timeout;
        loop {
            let r = self.curl(&[], path);
            // A poll on a loaded machine can time out (no body); only the deadline decides.
            let parsed = serde_json::from_slice::<serde_json::Value>(&r.body);
            if let Ok(v) = &parsed {
                if done(v) {
                    return v.clone();
                }
            }
            if Instant::now() > deadline {
                panic!(
                    "timed out polling {path}; last answer: status {}, {}\n{}\nserver log:\n{}",
                    r.status,
                    String::from_utf8_lossy(&r.body),
                    r.stderr,
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// SIGKILL, as in a crash.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM and wait for the process to exit (graceful shutdown); returns whether it exited
    /// within the timeout with success.
    pub fn terminate(&mut self, timeout: Duration) -> bool {
        let Some(mut c) = self.child.take() else {
            return true;
        };
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = c.try_wait() {
                return status.success();
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// One curl exchange.
#[derive(Debug)]
pub struct Curl {
    pub status: u16,
    /// Lower-cased names.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
    pub stderr: String,
}

impl Curl {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "not JSON ({e}), status {}: {}\n{}",
                self.status,
                String::from_utf8_lossy(&self.body),
                self.stderr
            )
        })
    }

    pub fn header(&self, name: &str) -> Option<&str> {
        let name = name.to_ascii_lowercase();
        self.headers
            .iter()
            .rev()
            .find(|(k, _)| *k == name)
            .map(|(_, v)| v.as_str())
    }

    /// Assert an error answer with this status and code; returns the body.
    pub fn expect_error(&self, status: u16, code: &str) -> serde_json::Value {
        let v = self.json();
        assert_eq!(
            (self.status, v["code"].as_str().unwrap_or("")),
            (status, code),
            "body: {v}"
        );
        assert!(
            v["message"].as_str().is_some_and(|m| !m.is_empty()),
            "no message: {v}"
        );
        v
    }
}
