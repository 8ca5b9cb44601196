//! A webhook receiver on loopback for the tests: verifies each delivery's Standard Webhooks
//! signature and answers 500 to the first `fail_first` requests (until `recover`), 204 to the
//! rest.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use base64::Engine;
use hmac::{Hmac, Mac};
use sha2::Sha256;

/// The secret the tests give the server, and its raw bytes.
pub const SECRET: &str = "whsec_dGhlLXRlc3RzLXdlYmhvb2stc2VjcmV0LTMyYnl0ZXM=";

#[derive(Debug, Clone)]
pub struct Delivery {
    pub path: String,
    pub id: String,
    pub timestamp: i64,
    pub body: serde_json::Value,
    /// The signature matched HMAC-SHA256 of `{id}.{timestamp}.{body}` under `SECRET`.
    pub signed: bool,
    pub answered: u16,
}

pub struct Receiver {
    pub addr: SocketAddr,
    pub seen: Arc<Mutex<Vec<Delivery>>>,
    fail_first: Arc<AtomicUsize>,
}

impl Receiver {
    pub fn start(fail_first: usize) -> Receiver {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let seen = Arc::new(Mutex::new(Vec::<Delivery>::new()));
        let log = seen.clone();
        let fail_first = Arc::new(AtomicUsize::new(fail_first));
        let failing = fail_first.clone();
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                let Ok(mut conn) = conn else { continue };
                let Some((path, headers, body)) = read_request(&mut conn) else {
                    continue;
                };
                let header = |k: &str| {
                    headers
                        .iter()
                        .find(|(n, _)| n == k)
                        .map(|(_, v)| v.clone())
                        .unwrap_or_default()
                };
                let id = header("webhook-id");
                let timestamp: i64 = header("webhook-timestamp").parse().unwrap_or(0);
                let signed = header("webhook-signature")
                    .split(' ')
                    .any(|s| s == sign(&id, timestamp, &body));
                let mut seen = log.lock().unwrap();
                let answered = if seen.len() < failing.load(Ordering::SeqCst) {
                    500
                } else {
                    204
                };
                seen.push(Delivery {
                    path,
                    id,
                    timestamp,
                    body: serde_json::from_slice(&body).unwrap_or(serde_json::Value::Null),
                    signed,
                    answered,
                });
                drop(seen);
                let reason = if answered == 500 {
                    "Internal Server Error"
                } else {
                    "No Content"
                };
                let _ = write!(
                    conn,
                    "HTTP/1.1 {answered} {reason}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
                );
            }
        });
        Receiver {
            addr,
            seen,
            fail_first,
        }
    }

    /// Answer 204 from now on.
    pub fn recover(&self) {
        self.fail_first.store(0, Ordering::SeqCst);
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn deliveries(&self) -> Vec<Delivery> {
        self.seen.lock().unwrap().clone()
    }
}

pub fn sign(id: &str, timestamp: i64, body: &[u8]) -> String {
    let key = base64::engine::general_purpose::STANDARD
        .decode(SECRET.strip_prefix("whsec_").unwrap())
        .unwrap();
    let mut mac = Hmac::<Sha256>::new_from_slice(&key).unwrap();
    mac.update(format!("{id}.{timestamp}.").as_bytes());
    mac.update(body);
    format!(
        "v1,{}",
        base64::engine::general_purpose::STANDARD.encode(mac.finalize().into_bytes())
    )
}

type Request = (String, Vec<(String, String)>, Vec<u8>);

fn read_request(conn: &mut std::net::TcpStream) -> Option<Request> {
    conn.set_read_timeout(Some(std::time::Duration::from_secs(10)))
        .ok()?;
    let mut reader = BufReader::new(conn.try_clone().ok()?);
    let mut line = String::new();
    reader.read_line(&mut line).ok()?;
    let path = line.split_whitespace().nth(1)?.to_string();
    let mut headers = Vec::new();
    loop {
        let mut h = String::new();
        reader.read_line(&mut h).ok()?;
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        let (k, v) = h.split_once(':')?;
        headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
    }
    let len: usize = headers
        .iter()
        .find(|(k, _)| k == "content-length")
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or(0);
    let mut body = vec![0; len];
    reader.read_exact(&mut body).ok()?;
    Some((path, headers, body))
}
