//! Webhooks: a job's events POSTed to the URL of its spec, signed per Standard Webhooks
//! (`webhook-id`, `webhook-timestamp`, `webhook-signature: v1,<base64 HMAC-SHA256>`), retried
//! with exponential backoff from a durable outbox in the job store (`store::Outbox`), each
//! attempt recorded as a `webhook` event of the job. Targets on
//! loopback, private, link-local or unspecified addresses are refused (the host is resolved and
//! every address checked, at submission and at each connection) unless the server allows the
//! host by name; redirects are not followed.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use base64::Engine;
use hmac::{Hmac, Mac};
use serde_json::{json, Value};
use sha2::Sha256;
use tokio_util::sync::CancellationToken;

use super::store::{now_ms, Delivery, EventKind, EventRecord, JobStore};

/// The signing key, from `whsec_<base64>`.
#[derive(Clone)]
pub struct Secret(Vec<u8>);

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(..)")
    }
}

impl Secret {
    pub fn parse(text: &str) -> anyhow::Result<Secret> {
        let b64 = text
            .trim()
            .strip_prefix("whsec_")
            .context("a webhook secret has the form whsec_<base64>")?;
        let key = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .context("the part after whsec_ is not base64")?;
        anyhow::ensure!(
            key.len() >= 24,
            "a webhook secret should hold at least 24 random bytes (e.g. `openssl rand -base64 32`)"
        );
        Ok(Secret(key))
    }

    /// `v1,<base64 of HMAC-SHA256("{id}.{timestamp}.{body}")>`.
    pub fn sign(&self, id: &str, timestamp: i64, body: &[u8]) -> String {
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.0).expect("HMAC takes any key length");
        mac.update(id.as_bytes());
        mac.update(b".");
        mac.update(timestamp.to_string().as_bytes());
        mac.update(b".");
        mac.update(body);
        let sig = base64::engine::general_purpose::STANDARD.encode(mac.finalize().into_bytes());
        format!("v1,{sig}")
    }
}

/// The server's webhook settings.
#[derive(Debug, Clone)]
pub struct WebhookConfig {
    /// Without a secret, jobs with a webhook are refused.
    pub secret: Option<Secret>,
    /// Host names (or IP literals) webhooks may target. Empty: any host whose every address is
    /// public. Otherwise only these, whatever their addresses.
    pub allowed_hosts: Vec<String>,
    /// Attempts per event, the first included.
    pub max_attempts: u32,
    /// Pause before the second attempt; doubled before each further one.
    pub backoff: Duration,
    /// Connect and response timeout of one attempt.
    pub timeout: Duration,
}

impl Default for WebhookConfig {
    fn default() -> Self {
        WebhookConfig {
            secret: None,
            allowed_hosts: Vec::new(),
            max_attempts: 9,
            backoff: Duration::from_secs(2),
            timeout: Duration::from_secs(10),
        }
    }
}

/// Why a webhook URL is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TargetError {
    #[error("this server sends no webhooks (it has no --webhook-secret)")]
    Disabled,
    #[error("`{0}` is not a webhook URL")]
    BadUrl(String),
    #[error("the host `{0}` is not in --webhook-allowed-hosts")]
    NotListed(String),
    #[error("the host `{host}` resolves to {addr}, a loopback, private, link-local or otherwise non-public address; webhooks go to public hosts only (a server may allow a host with --webhook-allowed-hosts)")]
    NotPublic { host: String, addr: IpAddr },
    #[error("the host `{host}` could not be resolved: {why}")]
    Unresolved { host: String, why: String },
}

impl WebhookConfig {
    fn listed(&self, host: &str) -> bool {
        let host = host.trim_start_matches('[').trim_end_matches(']');
        self.allowed_hosts.iter().any(|a| {
            a.trim()
                .trim_start_matches('[')
                .trim_end_matches(']')
                .eq_ignore_ascii_case(host)
        })
    }

    /// Whether the server may POST to `url`: its host resolved, every address checked. Used at
    /// submission (for a clear 4xx) and before each attempt (names may change).
    pub async fn check(&self, url: &str) -> Result<(), TargetError> {
        if self.secret.is_none() {
            return Err(TargetError::Disabled);
        }
        let parsed = url::Url::parse(url).map_err(|_| TargetError::BadUrl(url.into()))?;
        let host = parsed
            .host_str()
            .ok_or_else(|| TargetError::BadUrl(url.into()))?
            .to_string();
        let port = parsed.port_or_known_default().unwrap_or(80);
        if self.listed(&host) {
            return Ok(());
        }
        if !self.allowed_hosts.is_empty() {
            return Err(TargetError::NotListed(host));
        }
        let addrs = resolve(&host, port).await?;
        public_only(&host, &addrs)
    }
}

async fn resolve(host: &str, port: u16) -> Result<Vec<SocketAddr>, TargetError> {
    let bare = host.trim_start_matches('[').trim_end_matches(']');
    if let Ok(ip) = bare.parse::<IpAddr>() {
        return Ok(vec![SocketAddr::new(ip, port)]);
    }
    let addrs: Vec<SocketAddr> = tokio::net::lookup_host((bare, port))
        .await
        .map_err(|e| TargetError::Unresolved {
            host: host.into(),
            why: e.to_string(),
        })?
        .collect();
    if addrs.is_empty() {
        return Err(TargetError::Unresolved {
            host: host.into(),
            why: "no addresses".into(),
        });
    }
    Ok(addrs)
}

fn public_only(host: &str, addrs: &[SocketAddr]) -> Result<(), TargetError> {
    match addrs.iter().find(|a| !is_public(a.ip())) {
        Some(a) => Err(TargetError::NotPublic {
            host: host.into(),
            addr: a.ip(),
        }),
        None => Ok(()),
    }
}

/// Whether `ip` is globally reachable unicast, per the IANA IPv4 and IPv6 special-purpose
/// address registries. IPv6 forms that carry an IPv4 address (mapped, translated, NAT64, 6to4)
/// are judged by that address, since a connection to them reaches it. IPv6 outside 2000::/3
/// (IPv4-compatible ::/96, discard 100::/64, local NAT64 64:ff9b:1::/48, SRv6 5f00::/16, ULA,
/// link-local, multicast) is not global unicast at all.
pub fn is_public(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => is_public_v4(v4),
        IpAddr::V6(v6) => is_public_v6(v6),
    }
}

fn is_public_v6(ip: Ipv6Addr) -> bool {
    if let Some(v4) = embedded_v4(ip) {
        return is_public_v4(v4);
    }
    let s = ip.segments();
    let global_unicast = (s[0] & 0xe000) == 0x2000;
    // 2001::/23: IETF protocol assignments (Teredo, benchmarking, ORCHID); 2001:db8::/32 and
    // 3fff::/20: documentation.
    let special = match s[0] {
        0x2001 => s[1] < 0x0200 || s[1] == 0x0db8,
        _ => (s[0] & 0xfff0) == 0x3ff0,
    };
    global_unicast && !special
}

/// The IPv4 address inside an IPv6 form that a connection would reach: IPv4-mapped
/// (::ffff:0:0/96), IPv4-translated (::ffff:0:0:0/96), NAT64 (64:ff9b::/96) and 6to4 (2002::/16).
fn embedded_v4(ip: Ipv6Addr) -> Option<Ipv4Addr> {
    let s = ip.segments();
    let v4 = |hi: u16, lo: u16| Some(Ipv4Addr::from(((hi as u32) << 16) | lo as u32));
    match s {
        [0, 0, 0, 0, 0, 0xffff, hi, lo] | [0, 0, 0, 0, 0xffff, 0, hi, lo] => v4(hi, lo),
        [0x64, 0xff9b, 0, 0, 0, 0, hi, lo] => v4(hi, lo),
        [0x2002, hi, lo, ..] => v4(hi, lo),
        _ => None,
    }
}

fn is_public_v4(ip: Ipv4Addr) -> bool {
    let o = ip.octets();
    !(o[0] == 0 // "this network" 0.0.0.0/8
        || ip.is_loopback()
        || ip.is_private()
        || ip.is_link_local()
        || ip.is_multicast()
        || ip.is_documentation()
        || (o[0] == 100 && (o[1] & 0xc0) == 64) // shared 100.64.0.0/10
        || (o[0] == 192 && o[1] == 0 && o[2] == 0) // IETF protocol assignments 192.0.0.0/24
        || (o[0] == 192 && o[1] == 88 && o[2] == 99) // former 6to4 relay anycast 192.88.99.0/24
        || (o[0] == 198 && (o[1] & 0xfe) == 18) // benchmarking 198.18.0.0/15
        || o[0] >= 240) // reserved 240.0.0.0/4 and broadcast
}

/// Resolves names for the HTTP client and refuses any with a non-public address (unless the
/// host is allowed by name), so a name that changes after the submission check still cannot
/// reach the server's own network.
struct GuardedResolver {
    config: Arc<WebhookConfig>,
}

impl reqwest::dns::Resolve for GuardedResolver {
    fn resolve(&self, name: reqwest::dns::Name) -> reqwest::dns::Resolving {
        let config = self.config.clone();
        Box::pin(async move {
            let host = name.as_str().to_string();
            let addrs = resolve(&host, 0).await?;
            if !config.listed(&host) {
                public_only(&host, &addrs)?;
            }
            let iter: reqwest::dns::Addrs = Box::new(addrs.into_iter());
            Ok::<_, Box<dyn std::error::Error + Send + Sync>>(iter)
        })
    }
}

/// What the job service keeps for webhooks.
pub struct Webhooks {
    pub config: Arc<WebhookConfig>,
    client: reqwest::Client,
    /// The runtime deliveries run on (none when the service was started outside one).
    runtime: Option<tokio::runtime::Handle>,
}

impl Webhooks {
    pub fn new(config: WebhookConfig) -> anyhow::Result<Webhooks> {
        let config = Arc::new(config);
        let client = reqwest::Client::builder()
            .redirect(reqwest::redirect::Policy::none())
            // A proxy from the environment would connect to hosts this module never checked.
            .no_proxy()
            .dns_resolver(Arc::new(GuardedResolver {
                config: config.clone(),
            }))
            .connect_timeout(config.timeout)
            .timeout(config.timeout)
            .user_agent(concat!("material-transfer/", env!("CARGO_PKG_VERSION")))
            .build()
            .context("building the webhook HTTP client")?;
        Ok(Webhooks {
            config,
            client,
            runtime: tokio::runtime::Handle::try_current().ok(),
        })
    }
}

/// Deliveries one server makes at once at most (of each job one at a time, in order).
const IN_FLIGHT: usize = 16;

/// How often the dispatcher reads the outbox when nothing woke it (another server's lease on a
/// delivery ran out; a retry came due).
const POLL: Duration = Duration::from_secs(1);

/// The longest pause between two attempts at one event.
const MAX_PAUSE: Duration = Duration::from_secs(600);

/// The `webhook-id` of the delivery of event `event_id` of job `job`: the same for every attempt.
pub fn message_id(job: &str, event_id: i64) -> String {
    format!("msg_{job}_{event_id}")
}

/// The pause after failed attempt `attempt` (1 = the first): `backoff`, doubled each time.
fn pause_after(cfg: &WebhookConfig, attempt: u32) -> Duration {
    cfg.backoff
        .saturating_mul(2u32.saturating_pow(attempt.saturating_sub(1)))
        .min(MAX_PAUSE)
}

/// Who holds a delivery: the replica, or `local`, the one server of a data folder.
pub(crate) fn owner(replica: Option<&str>) -> String {
    replica.unwrap_or("local").to_string()
}

/// Delivers from the job store's outbox until shutdown.
#[derive(Clone)]
pub(crate) struct Dispatcher {
    pub store: Arc<dyn JobStore>,
    pub hooks: Arc<Webhooks>,
    pub shutdown: CancellationToken,
    /// The name this server holds its deliveries under (`owner`).
    pub owner: String,
}

impl Dispatcher {
    /// Start delivering. Deliveries this server held when it last stopped are given back first,
    /// so they resume at once.
    pub fn start(self) -> anyhow::Result<()> {
        if self.hooks.config.secret.is_none() {
            return Ok(()); // no job with a webhook is accepted
        }
        let Some(rt) = self.hooks.runtime.clone() else {
            tracing::warn!("no async runtime: webhooks are not delivered");
            return Ok(());
        };
        self.store.release_deliveries(&self.owner).map_err(|e| {
            anyhow::anyhow!("giving back the webhook deliveries of the last run: {e}")
        })?;
        rt.spawn(self.run());
        Ok(())
    }

    async fn run(self) {
        let cfg = self.hooks.config.clone();
        // Long enough for one attempt (its check, connect and answer) with room to spare.
        let lease = cfg.timeout * 2 + Duration::from_secs(5);
        let mut wake = self.store.subscribe();
        let mut in_flight = tokio::task::JoinSet::new();
        loop {
            wake.borrow_and_update();
            let mut pause = POLL;
            let room = IN_FLIGHT - in_flight.len();
            if room > 0 {
                match self.store.claim_deliveries(&self.owner, lease, room) {
                    Ok(claimed) => {
                        if let Some(due) = claimed.next_due_ms {
                            let wait = (due - now_ms()).max(0) as u64;
                            pause = pause.min(Duration::from_millis(wait));
                        }
                        for d in claimed.deliveries {
                            let span = super::job_span(&d.event.job_id);
                            let task = self.clone().attempt(d);
                            in_flight.spawn(tracing::Instrument::instrument(task, span));
                        }
                    }
                    Err(e) => tracing::warn!("reading the webhook outbox: {e}"),
                }
            }
            tokio::select! {
                _ = self.shutdown.cancelled() => break,
                changed = wake.changed() => if changed.is_err() { break },
                Some(_) = in_flight.join_next(), if !in_flight.is_empty() => {}
                _ = tokio::time::sleep(pause) => {}
            }
        }
        // Attempts cut short here are made again after the restart (at least once, same id).
        in_flight.abort_all();
        if let Err(e) = self.store.release_deliveries(&self.owner) {
            tracing::warn!("giving back the webhook deliveries: {e}");
        }
    }

    /// One attempt at one delivery, recorded in the job's events, then done or due again.
    async fn attempt(self, d: Delivery) {
        let hooks = &self.hooks;
        let cfg = &hooks.config;
        let Some(secret) = &cfg.secret else {
            return;
        };
        let ev = &d.event;
        let msg_id = message_id(&ev.job_id, ev.id);
        let kind = format!("job.{}", ev.kind.as_str());
        // The body is the same for every attempt; only the timestamp header and signature change.
        let body = json!({
            "type": kind,
            "timestamp": ev.data["at"],
            "data": ev.data,
        })
        .to_string();
        let attempt = d.attempts + 1;
        let now = time::OffsetDateTime::now_utc().unix_timestamp();
        let outcome = match cfg.check(&d.url).await {
            Err(e) => Err(e.to_string()),
            Ok(()) => hooks
                .client
                .post(&d.url)
                .header("content-type", "application/json")
                .header("webhook-id", &msg_id)
                .header("webhook-timestamp", now.to_string())
                .header(
                    "webhook-signature",
                    secret.sign(&msg_id, now, body.as_bytes()),
                )
                .body(body)
                .send()
                .await
                .map(|r| r.status().as_u16())
                .map_err(|e| describe(&e)),
        };
        let (status, error) = match &outcome {
            Ok(s) if (200..300).contains(s) => (Some(*s), None),
            Ok(s) => (Some(*s), Some(format!("the receiver answered {s}"))),
            Err(e) => (None, Some(e.clone())),
        };
        let delivered = error.is_none();
        let last = delivered || attempt >= cfg.max_attempts.max(1);
        let retry_in = (!last).then(|| pause_after(cfg, attempt));
        let record = json!({
            "webhook_id": msg_id,
            "event_id": ev.id,
            "type": kind,
            "attempt": attempt,
            "status": status,
            "error": error,
            "delivered": delivered,
            "retry_in_seconds": retry_in.map(|d| d.as_secs_f64()),
        });
        match &error {
            None => tracing::info!(webhook_id = %msg_id, attempt, "webhook delivered"),
            Some(e) => tracing::warn!(webhook_id = %msg_id, attempt, "webhook attempt failed: {e}"),
        }
        let retry_at = retry_in.map(|p| now_ms() + p.as_millis() as i64);
        if let Err(e) = self
            .store
            .finish_delivery(&d, &self.owner, record, retry_at)
        {
            tracing::warn!(webhook_id = %msg_id, "webhook attempt not recorded: {e}");
        }
    }
}

/// A client error as one line, with its cause (the resolver's refusal, a refused connection).
fn describe(e: &reqwest::Error) -> String {
    let mut text = e.to_string();
    let mut cause = std::error::Error::source(e);
    while let Some(c) = cause {
        text = format!("{text}: {c}");
        cause = c.source();
    }
    crate::service::store::without_paths(&text)
}

/// The delivery records of a job, oldest first, as `GET /jobs/{id}/webhooks` shows them.
pub fn deliveries(events: &[EventRecord]) -> Vec<Value> {
    events
        .iter()
        .filter(|e| e.kind == EventKind::Webhook)
        .map(|e| {
            let mut d = e.data.clone();
            if let Some(obj) = d.as_object_mut() {
                for k in ["id", "kind", "job_id"] {
                    obj.remove(k);
                }
            }
            d
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_that_reach_the_servers_own_network_are_not_public() {
        for ip in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "0.0.0.0",
            "100.64.0.1",
            "255.255.255.255",
            "224.0.0.1",
            "::1",
            "::",
            "fe80::1",
            "fd00::1",
            "::ffff:127.0.0.1",
            "::ffff:10.0.0.1",
            "64:ff9b::a00:1",
            // IPv4-compatible, IPv4-translated and other embedded or non-global IPv6 forms.
            "::127.0.0.1",
            "::a9fe:a9fe",
            "::10.0.0.1",
            "::8.8.8.8",
            "::ffff:0:7f00:1",
            "::ffff:0:a00:1",
            "100::1",
            "64:ff9b:1::a00:1",
            "2002:7f00:1::1",
            "2002:c0a8:101::1",
            "2001::1",
            "2001:2::1",
            "2001:db8::1",
            "3fff::1",
            "5f00::1",
            "fec0::1",
            "ff02::1",
            // IPv4 blocks of the special-purpose registry.
            "192.0.0.8",
            "192.0.2.1",
            "192.88.99.1",
            "198.18.0.1",
            "198.51.100.1",
            "203.0.113.1",
            "240.0.0.1",
        ] {
            assert!(!is_public(ip.parse().unwrap()), "{ip}");
        }
        for ip in [
            "8.8.8.8",
            "1.1.1.1",
            "2606:4700:4700::1111",
            "::ffff:8.8.8.8",
            "::ffff:0:808:808",
            "64:ff9b::808:808",
            "2002:808:808::1",
            "2001:4860:4860::8888",
        ] {
            assert!(is_public(ip.parse().unwrap()), "{ip}");
        }
    }

    #[test]
    fn signatures_follow_standard_webhooks() {
        // The example of the Standard Webhooks specification's reference libraries.
        let secret = Secret::parse("whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw").unwrap();
        let sig = secret.sign(
            "msg_p5jXN8AQM9LWM0D4loKWxJek",
            1614265330,
            br#"{"test": 2432232314}"#,
        );
        assert_eq!(sig, "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE=");
        assert!(Secret::parse("MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw").is_err());
        assert!(Secret::parse("whsec_c2hvcnQ=").is_err(), "too short");
    }

    #[tokio::test]
    async fn private_targets_are_refused_unless_listed() {
        let cfg = WebhookConfig {
            secret: Some(Secret(vec![7; 32])),
            ..Default::default()
        };
        for url in [
            "http://127.0.0.1:9/h",
            "http://localhost/h",
            "http://10.0.0.8/h",
            "http://[::1]:8080/h",
            "http://169.254.169.254/latest/meta-data",
            "http://[::127.0.0.1]/h",
            "http://[::a9fe:a9fe]/latest/meta-data",
            "http://[::ffff:0:7f00:1]/h",
            "http://[100::1]/h",
        ] {
            assert!(
                matches!(cfg.check(url).await, Err(TargetError::NotPublic { .. })),
                "{url}: {:?}",
                cfg.check(url).await
            );
        }
        let listed = WebhookConfig {
            allowed_hosts: vec!["127.0.0.1".into()],
            ..cfg.clone()
        };
        assert_eq!(listed.check("http://127.0.0.1:9/h").await, Ok(()));
        assert_eq!(
            listed.check("http://10.0.0.8/h").await,
            Err(TargetError::NotListed("10.0.0.8".into()))
        );
        let off = WebhookConfig::default();
        assert_eq!(
            off.check("http://127.0.0.1/h").await,
            Err(TargetError::Disabled)
        );
    }
}
