//! A throwaway PostgreSQL server for tests: `initdb` into a temporary folder, then `postgres` on
//! a free port of 127.0.0.1 with its socket in that folder. PostgreSQL refuses to run as root,
//! so as root (CI containers) both run as the `postgres` user when there is one, else as
//! `nobody`. Missing binaries skip the test locally and fail it under `CI=true` (`.ci/run`
//! installs Debian's `postgresql`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Postgres {
    child: Option<Child>,
    dir: tempfile::TempDir,
    /// `postgres://postgres@127.0.0.1:PORT/postgres`
    pub url: String,
}

/// A PostgreSQL binary: on PATH, or in Debian's versioned folder (newest first).
fn find(name: &str) -> Option<PathBuf> {
    if let Some(paths) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&paths) {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .map(|e| e.path().join("bin").join(name))
        .filter(|p| p.is_file())
        .collect();
    versions.sort();
    versions.pop()
}

fn output(cmd: &mut Command) -> Option<String> {
    let out = cmd.output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// `setpriv` arguments that drop root to an unprivileged user, or none when not root.
fn unprivileged(dir: &Path) -> Vec<String> {
    if output(Command::new("id").arg("-u")).as_deref() != Some("0") {
        return Vec::new();
    }
    let user = ["postgres", "nobody"]
        .into_iter()
        .find(|u| output(Command::new("id").args(["-u", u])).is_some())
        .expect("running as root and there is neither a `postgres` nor a `nobody` user");
    let uid = output(Command::new("id").args(["-u", user])).unwrap();
    let gid = output(Command::new("id").args(["-g", user])).unwrap();
    let ok = Command::new("chown")
        .args(["-R", &format!("{uid}:{gid}")])
        .arg(dir)
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "chown of {} failed", dir.display());
    vec![
        "setpriv".into(),
        format!("--reuid={uid}"),
        format!("--regid={gid}"),
        "--clear-groups".into(),
    ]
}

fn command(prefix: &[String], bin: &Path) -> Command {
    match prefix.split_first() {
        Some((first, rest)) => {
            let mut c = Command::new(first);
            c.args(rest).arg(bin);
            c
        }
        None => Command::new(bin),
    }
}

/// A fresh server, or `None` (with a message) when PostgreSQL is not installed here.
pub fn postgres() -> Option<Postgres> {
    let (Some(initdb), Some(server)) = (find("initdb"), find("postgres")) else {
        let msg = "PostgreSQL is not installed (no `initdb`/`postgres` on PATH or under /usr/lib/postgresql/*/bin; Debian: apt-get install postgresql)";
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{msg}; CI must run this test");
        }
        eprintln!("skipping: {msg}");
        return None;
    };
    let dir = tempfile::tempdir().expect("temp dir");
    let prefix = unprivileged(dir.path());
    let data = dir.path().join("data");
    let out = command(&prefix, &initdb)
        .arg("-D")
        .arg(&data)
        .args(["-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"])
        .stdin(Stdio::null())
        .output()
        .expect("running initdb");
    assert!(
        out.status.success(),
        "initdb failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let log = std::fs::File::create(dir.path().join("postgres.log")).expect("log file");
    let child = command(&prefix, &server)
        .arg("-D")
        .arg(&data)
        .arg("-k")
        .arg(dir.path())
        .args(["-p", &port.to_string()])
        .args(["-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"])
        .args(["-c", "synchronous_commit=off", "-c", "full_page_writes=off"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("starting postgres");
    let pg = Postgres {
        child: Some(child),
        url: format!("postgres://postgres@127.0.0.1:{port}/postgres"),
        dir,
    };
    pg.wait_ready(port);
    Some(pg)
}

impl Postgres {
    fn wait_ready(&self, port: u16) {
        let isready = find("pg_isready");
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let ready = match &isready {
                Some(bin) => Command::new(bin)
                    .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-U", "postgres"])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .status()
                    .is_ok_and(|s| s.success()),
                None => std::net::TcpStream::connect(("127.0.0.1", port)).is_ok(),
            };
            if ready {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "postgres did not start:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("postgres.log")).unwrap_or_default()
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // Immediate shutdown: the backends exit with the postmaster.
            let _ = Command::new("kill")
                .args(["-QUIT", &c.id().to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(10);
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
