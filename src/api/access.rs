//! Who may call: API keys (stored as sha256) that each see only their own jobs, the `Origin` check (CORS off unless allowed) and the `Host` allow-list.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, RwLock};

use anyhow::Context;
use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

use super::{ApiError, AppState};

/// Who sent a request, once its key was checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    /// The key's name; `None` on a server without keys.
    pub name: Option<String>,
    /// Sees every job.
    pub admin: bool,
}

impl Caller {
    /// The caller of a server without keys: everyone sees everything.
    pub fn open() -> Caller {
        Caller {
            name: None,
            admin: true,
        }
    }

    /// Whether the caller may see a job submitted by `owner`.
    pub fn sees(&self, owner: Option<&str>) -> bool {
        self.admin || (self.name.is_some() && self.name.as_deref() == owner)
    }

    /// The owner filter of listings: `None` lists everything.
    pub fn filter(&self) -> Option<&str> {
        if self.admin {
            None
        } else {
            self.name.as_deref()
        }
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        // The access layer puts it there; a router without that layer is an open server.
        Ok(parts
            .extensions
            .get::<Caller>()
            .cloned()
            .unwrap_or_else(Caller::open))
    }
}

/// The configured keys, by the sha256 of the key. Clones share one set, so `replace` (the key
/// file read again on SIGHUP) reaches every router that holds them.
#[derive(Debug, Clone, Default)]
pub struct ApiKeys {
    by_hash: Arc<RwLock<HashMap<[u8; 32], Caller>>>,
}

impl ApiKeys {
    /// Read a key file: one key per line, `<name> <sha256 of the key, hex> [admin]`; `#` starts a
    /// comment. The keys themselves never touch the disk (`printf %s KEY | sha256sum`).
    pub fn load(path: &Path) -> anyhow::Result<ApiKeys> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the API key file {}", path.display()))?;
        ApiKeys::parse(&text).with_context(|| format!("in the API key file {}", path.display()))
    }

    pub fn parse(text: &str) -> anyhow::Result<ApiKeys> {
        let mut by_hash = HashMap::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let words: Vec<&str> = line.split_whitespace().collect();
            let (name, hash, admin) = match words.as_slice() {
                [name, hash] => (*name, *hash, false),
                [name, hash, "admin"] => (*name, *hash, true),
                _ => anyhow::bail!("line {}: expected `<name> <sha256 hex> [admin]`", n + 1),
            };
            anyhow::ensure!(
                name.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.@".contains(c)),
                "line {}: a key name is letters, digits and - _ . @",
                n + 1
            );
            let hash = hash.strip_prefix("sha256:").unwrap_or(hash);
            let bytes: [u8; 32] = hex::decode(hash)
                .ok()
                .and_then(|b| b.try_into().ok())
                .with_context(|| {
                    format!("line {}: the hash is not 64 hex digits (sha256)", n + 1)
                })?;
            let caller = Caller {
                name: Some(name.to_string()),
                admin,
            };
            anyhow::ensure!(
                by_hash.insert(bytes, caller).is_none(),
                "line {}: the same key is listed twice",
                n + 1
            );
        }
        anyhow::ensure!(
            !by_hash.is_empty(),
            "no keys (a server with keys needs at least one)"
        );
        Ok(ApiKeys {
            by_hash: Arc::new(RwLock::new(by_hash)),
        })
    }

    /// Take `other`'s keys in place of these, for every holder of a clone.
    pub fn replace(&self, other: ApiKeys) {
        let keys = other.map().clone();
        *self.by_hash.write().unwrap_or_else(|p| p.into_inner()) = keys;
    }

    fn map(&self) -> std::sync::RwLockReadGuard<'_, HashMap<[u8; 32], Caller>> {
        self.by_hash.read().unwrap_or_else(|p| p.into_inner())
    }

    pub fn len(&self) -> usize {
        self.map().len()
    }

    pub fn is_empty(&self) -> bool {
        self.map().is_empty()
    }

    fn lookup(&self, key: &str) -> Option<Caller> {
        let digest: [u8; 32] = Sha256::digest(key.as_bytes()).into();
        self.map().get(&digest).cloned()
    }
}

/// The access policy of a router.
#[derive(Debug, Clone, Default)]
pub struct Access {
    /// `None`: no keys, everything is open.
    pub keys: Option<ApiKeys>,
    /// Origins (`https://app.example:8443`) whose browser requests are served, with CORS
    /// headers; `*` allows every origin. Same-origin requests are always served.
    pub allowed_origins: Vec<String>,
    /// Host names (no port) requests may be addressed to; `None` accepts any. Set for a server
    /// bound to loopback, so a page of another site cannot reach it by DNS rebinding.
    pub allowed_hosts: Option<Vec<String>>,
}

impl Access {
    /// The host names a loopback-bound server answers to by default.
    pub fn loopback_hosts() -> Vec<String> {
        ["localhost", "127.0.0.1", "[::1]", "::1"]
            .map(String::from)
            .to_vec()
    }
}

fn host_name(authority: &str) -> &str {
    // `[::1]:8080` keeps its brackets; `name:port` loses the port.
    if authority.starts_with('[') {
        return authority.split_inclusive(']').next().unwrap_or(authority);
    }
    authority.rsplit_once(':').map_or(authority, |(h, _)| h)
}

fn key_of(headers: &HeaderMap) -> Option<&str> {
    if let Some(v) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    {
        let v = v.trim();
        if v.len() > 7 && v[..7].eq_ignore_ascii_case("bearer ") {
            return Some(v[7..].trim());
        }
    }
    headers
        .get("x-api-key")
        .and_then(|v| v.to_str().ok())
        .map(str::trim)
}

/// Routes that need no API key even on a server with keys: probes of load balancers and
/// orchestrators, the Prometheus scrape and the contract, none of which shows a job.
pub const OPEN_PATHS: &[&str] = &["/health", "/ready", "/metrics", "/openapi.json"];

/// The middleware: `Host`, then `Origin` (and CORS preflights), then the API key.
pub(super) async fn check(State(app): State<AppState>, mut req: Request, next: Next) -> Response {
    let access = &app.inner.access;
    let headers = req.headers();
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    if let Some(allowed) = &access.allowed_hosts {
        let ok = host
            .as_deref()
            .is_some_and(|h| allowed.iter().any(|a| a.eq_ignore_ascii_case(host_name(h))));
        if !ok {
            return ApiError::HostNotAllowed(host.unwrap_or_default()).into_response();
        }
    }
    let mut cors_origin = None;
    if let Some(origin) = headers.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("").to_string();
        // `http://host:port` of the request itself: a page of this server.
        let same = host.as_deref().is_some_and(|h| {
            origin
                .split_once("://")
                .is_some_and(|(_, rest)| rest.eq_ignore_ascii_case(h))
        });
        let listed = access
            .allowed_origins
            .iter()
            .any(|o| o == "*" || o.eq_ignore_ascii_case(&origin));
        if !same && !listed {
            return ApiError::OriginNotAllowed(origin).into_response();
        }
        if listed && !same {
            cors_origin = HeaderValue::from_str(&origin).ok();
        }
    }
    if let Some(origin) = &cors_origin {
        if req.method() == Method::OPTIONS
            && req
                .headers()
                .contains_key(header::ACCESS_CONTROL_REQUEST_METHOD)
        {
            let mut resp = StatusCode::NO_CONTENT.into_response();
            let h = resp.headers_mut();
            h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin.clone());
            h.insert(
                header::ACCESS_CONTROL_ALLOW_METHODS,
                HeaderValue::from_static("GET, POST, DELETE"),
            );
            h.insert(
                header::ACCESS_CONTROL_ALLOW_HEADERS,
                HeaderValue::from_static("authorization, x-api-key, content-type, last-event-id"),
            );
            h.insert(
                header::ACCESS_CONTROL_MAX_AGE,
                HeaderValue::from_static("600"),
            );
            h.insert(header::VARY, HeaderValue::from_static("Origin"));
            return resp;
        }
    }
    let caller = match &access.keys {
        None => Caller::open(),
        // The page's files hold no data; the page asks for the key and sends it with its calls.
        Some(_)
            if OPEN_PATHS.contains(&req.uri().path())
                || super::page::PATHS.contains(&req.uri().path()) =>
        {
            Caller::open()
        }
        Some(keys) => match key_of(req.headers()) {
            None | Some("") => {
                return ApiError::Unauthorized(
                    "this server needs an API key: send `Authorization: Bearer <key>`".into(),
                )
                .into_response()
            }
            Some(key) => match keys.lookup(key) {
                Some(c) => c,
                None => {
                    return ApiError::Unauthorized("the API key is not known here".into())
                        .into_response()
                }
            },
        },
    };
    req.extensions_mut().insert(caller);
    let mut resp = next.run(req).await;
    if let Some(origin) = cors_origin {
        resp.headers_mut()
            .insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin);
        resp.headers_mut()
            .append(header::VARY, HeaderValue::from_static("Origin"));
    }
    resp
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sha(s: &str) -> String {
        hex::encode(Sha256::digest(s.as_bytes()))
    }

    #[test]
    fn key_files() {
        let text = format!(
            "# team keys\nalice {}\nops sha256:{} admin  # on call\n",
            sha("k1"),
            sha("k2")
        );
        let keys = ApiKeys::parse(&text).unwrap();
        assert_eq!(keys.len(), 2);
        assert_eq!(keys.lookup("k1").unwrap().name.as_deref(), Some("alice"));
        assert!(keys.lookup("k2").unwrap().admin);
        assert_eq!(keys.lookup("k3"), None);
        assert!(
            ApiKeys::parse("alice k1").is_err(),
            "plain keys are refused"
        );
        assert!(ApiKeys::parse("").is_err());
        assert!(ApiKeys::parse(&format!("a {0}\nb {0}", sha("x"))).is_err());
    }

    #[test]
    fn hosts_and_ownership() {
        assert_eq!(host_name("localhost:8080"), "localhost");
        assert_eq!(host_name("[::1]:8080"), "[::1]");
        assert_eq!(host_name("127.0.0.1"), "127.0.0.1");
        let alice = Caller {
            name: Some("alice".into()),
            admin: false,
        };
        assert!(alice.sees(Some("alice")));
        assert!(!alice.sees(Some("bob")));
        assert!(!alice.sees(None));
        assert!(Caller::open().sees(Some("bob")));
    }
}
