//! Persistence of jobs and their events: the interface the job system uses (`JobStore`), the
//! records both stores share, and the two stores: the embedded SQLite one (`sqlite`) and the
//! shared PostgreSQL one (`pg`). Both map their rows through `rows`.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::watch;

use super::state::{IllegalTransition, JobState};
use crate::error_code::ErrorCode;
use crate::job::{Phase, Progress, ResolvedSpec, ResultFile};

pub mod pg;
mod rows;
mod sqlite;

pub use pg::PgStore;
pub use sqlite::SqliteStore;

/// Why a job failed, as shown to the client.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobError {
    pub code: String,
    pub message: String,
}

impl JobError {
    /// `message` is shown to clients: server paths in it are cut to their last component.
    pub fn new(code: ErrorCode, message: &str) -> JobError {
        JobError {
            code: code.as_str().into(),
            message: without_paths(message),
        }
    }
}

/// `text` with every absolute path cut to its file name: error chains name server files
/// ("reading /srv/data/jobs/<id>/inputs/target0: ..."), which clients must not learn.
pub fn without_paths(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    let mut prev: Option<char> = None;
    while let Some(c) = rest.chars().next() {
        let starts_token = prev.is_none_or(|p| p.is_whitespace() || "([{`'\"=,".contains(p));
        if c == '/' && starts_token {
            let end = rest
                .find(|ch: char| ch.is_whitespace() || ")]}`'\",;".contains(ch))
                .unwrap_or(rest.len());
            let token = &rest[..end];
            if token[1..].contains('/') {
                out.push_str(token.rsplit('/').next().unwrap_or(""));
                prev = token.chars().last();
                rest = &rest[end..];
                continue;
            }
        }
        out.push(c);
        prev = Some(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

/// One job as stored.
#[derive(Debug, Clone)]
pub struct JobRecord {
    pub seq: i64,
    pub id: String,
    pub state: JobState,
    pub phase: Phase,
    pub iteration: u32,
    pub total: u32,
    pub losses: BTreeMap<String, f32>,
    pub eta_secs: Option<f64>,
    pub spec: ResolvedSpec,
    pub error: Option<JobError>,
    pub files: Vec<ResultFile>,
    pub summary: Option<Value>,
    /// How many times a worker started the job (more than 1 after a resume).
    pub attempts: u32,
    pub created_ms: i64,
    pub started_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    pub updated_ms: i64,
    /// Name of the API key that submitted the job (`None` on a server without keys).
    pub owner: Option<String>,
    /// The replica that runs or ran the job's latest attempt (`None` with the embedded store,
    /// where one server runs everything).
    pub replica: Option<String>,
}

/// The kinds of event a job emits, in the order a client sees them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    /// The job changed state.
    State,
    /// Iteration progress (throttled).
    Progress,
    /// A preview image was written.
    Preview,
    /// The job reached a terminal state; the last event a job's stream shows.
    End,
    /// One webhook delivery attempt (kept with the job's events, not streamed).
    Webhook,
}

impl EventKind {
    pub const ALL: [EventKind; 5] = [
        EventKind::State,
        EventKind::Progress,
        EventKind::Preview,
        EventKind::End,
        EventKind::Webhook,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::State => "state",
            EventKind::Progress => "progress",
            EventKind::Preview => "preview",
            EventKind::End => "end",
            EventKind::Webhook => "webhook",
        }
    }

    pub(crate) fn parse(s: &str) -> EventKind {
        EventKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .unwrap_or(EventKind::State)
    }
}

#[derive(Debug, Clone)]
pub struct EventRecord {
    pub id: i64,
    pub job_id: String,
    pub kind: EventKind,
    /// The client-facing event body (`id`, `job_id`, `kind`, `at` and the kind's fields).
    pub data: Value,
}

/// What else changes together with a state change.
#[derive(Debug, Default)]
pub struct TransitionUpdate {
    pub phase: Option<Phase>,
    pub error: Option<JobError>,
    pub files: Option<Vec<ResultFile>>,
    pub summary: Option<Value>,
    /// A human-readable reason recorded in the state event (e.g. "resumed after restart").
    pub reason: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("no job with id `{0}`")]
    NotFound(String),
    #[error(transparent)]
    Illegal(#[from] IllegalTransition),
    /// Another replica took the running job over (this one's lease on it expired): its
    /// changes are refused so two replicas never both record an outcome.
    #[error("job `{0}` is no longer held by this replica (its lease expired and another replica took it over)")]
    LeaseLost(String),
    #[error("database: {0:#}")]
    Db(#[from] anyhow::Error),
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        StoreError::Db(e.into())
    }
}

pub fn now_ms() -> i64 {
    (time::OffsetDateTime::now_utc().unix_timestamp_nanos() / 1_000_000) as i64
}

/// RFC 3339 text of a millisecond timestamp, as every timestamp appears in the API.
pub fn rfc3339(ms: i64) -> String {
    let t = time::OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000)
        .unwrap_or(time::OffsetDateTime::UNIX_EPOCH);
    t.format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}

/// A webhook delivery waiting in the outbox.
#[derive(Debug, Clone)]
pub struct Delivery {
    /// The event delivered; its id names the delivery (`webhook-id`) on every attempt.
    pub event: EventRecord,
    pub url: String,
    /// Attempts made before this one.
    pub attempts: u32,
}

/// Deliveries claimed from the outbox, and when the next one not claimed comes due.
#[derive(Debug, Default)]
pub struct Claimed {
    pub deliveries: Vec<Delivery>,
    pub next_due_ms: Option<i64>,
}

/// The webhook outbox: each event that a job's webhook asks for is queued in the transaction that
/// appends the event, and stays until it is delivered or out of attempts, so a server that
/// restarts, or another replica, goes on with it. A server claims deliveries under a lease; one
/// whose server died is claimed again once its lease runs out.
pub trait Outbox {
    /// Claim up to `limit` due deliveries for `owner`, held for `lease`: of each job only its
    /// oldest waiting delivery, so a job's events arrive in order.
    fn claim_deliveries(
        &self,
        owner: &str,
        lease: Duration,
        limit: usize,
    ) -> Result<Claimed, StoreError>;
    /// Record one attempt (`record`, a `webhook` event of the job) and, with `retry_at_ms`, wait
    /// for the next; without, the delivery is done (delivered, or out of attempts).
    fn finish_delivery(
        &self,
        delivery: &Delivery,
        owner: &str,
        record: Value,
        retry_at_ms: Option<i64>,
    ) -> Result<(), StoreError>;
    /// Give back every delivery `owner` holds (at start and at shutdown).
    fn release_deliveries(&self, owner: &str) -> Result<(), StoreError>;
}

/// Of each job, only the outbox row (`o`) with no older one waiting: a job's events go in order.
pub(crate) const OLDEST_OF_ITS_JOB: &str = "NOT EXISTS (SELECT 1 FROM webhook_outbox e \
     WHERE e.job_id = o.job_id AND e.event_id < o.event_id)";

/// The event kinds a job's webhook gets, as the stores keep them (`,state,end,`), so that one
/// kind is found as `,kind,` in SQL.
pub(crate) fn webhook_kinds(spec: &ResolvedSpec) -> Option<(String, String)> {
    spec.webhook
        .as_ref()
        .map(|w| (w.url.clone(), format!(",{},", w.events.join(","))))
}

/// What the job system asks of its store, implemented by the embedded SQLite store (`SqliteStore`)
/// and the shared PostgreSQL one (`PgStore`). Calls block the calling thread for
/// one short query or transaction.
pub trait JobStore: Outbox + Send + Sync {
    /// Insert a new queued job and its first event.
    fn insert(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
    ) -> Result<JobRecord, StoreError> {
        match self.insert_with(id, spec, owner, None)? {
            Inserted::New(rec) => Ok(rec),
            Inserted::Existing { job, .. } => Ok(job),
        }
    }
    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// Jobs newest first, optionally of one state and one owner, strictly older than
    /// `before_seq`.
    fn list(
        &self,
        state: Option<JobState>,
        owner: Option<&str>,
        before_seq: Option<i64>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError>;
    /// Change a job's state through `JobState::transition`, atomically with its side fields and
    /// its events (`state`, plus `end` when the new state is terminal).
    fn transition(
        &self,
        id: &str,
        to: JobState,
        update: TransitionUpdate,
    ) -> Result<JobRecord, StoreError>;
    /// Record progress of a running job; with `event`, also append a progress event. Returns
    /// false (and writes nothing) when the job is no longer running here.
    fn progress(
        &self,
        id: &str,
        p: &Progress,
        eta_secs: Option<f64>,
        event: bool,
    ) -> Result<bool, StoreError>;
    /// `insert` under an idempotency key: when `owner` already has a job with `idem.key`, that
    /// job is returned (with the request digest it was stored with) and nothing is inserted. The
    /// check and the insert are one transaction, so two racing submissions get one job.
    fn insert_idempotent(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: &Idempotency,
    ) -> Result<Inserted, StoreError> {
        self.insert_with(id, spec, owner, Some(idem))
    }
    /// `insert`, under `idem` when given: the one insertion both of the above make.
    fn insert_with(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: Option<&Idempotency>,
    ) -> Result<Inserted, StoreError>;
    /// The job `owner` submitted with the idempotency key `key`, and the request digest it was
    /// stored with.
    fn find_idempotent(
        &self,
        owner: Option<&str>,
        key: &str,
    ) -> Result<Option<(JobRecord, String)>, StoreError>;
    /// Append an event with no state change (previews), only while the job runs here.
    fn event_if_running(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError>;
    /// Append an event to a job in any state (records about the job, such as webhook
    /// deliveries); false when the job does not exist.
    fn event(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError>;
    /// Events of a job with id greater than `after`, oldest first.
    fn events_after(
        &self,
        job_id: &str,
        after: i64,
        limit: u32,
    ) -> Result<Vec<EventRecord>, StoreError>;
    /// Jobs to put in the in-process queue at start, oldest first (the embedded store re-queues
    /// what was running; a shared store is the queue itself and returns none).
    fn recover(&self) -> Result<Vec<String>, StoreError>;
    /// Terminal jobs that finished before `before_ms`.
    fn expired(&self, before_ms: i64) -> Result<Vec<String>, StoreError>;
    /// Remove a job and its events. The caller removes its files.
    fn delete(&self, id: &str) -> Result<bool, StoreError>;
    /// Wakes (with the id of a recent event) whenever an event may have been appended.
    fn subscribe(&self) -> watch::Receiver<i64>;
    /// Whether the database takes writes (a statement that writes nothing, refused all the same
    /// by a read-only database, file or transaction), so a server started on one says so at once.
    fn check_writable(&self) -> Result<(), StoreError>;
    /// Make every write fail or work again: a storage-fault drill for tests and operators.
    #[doc(hidden)]
    fn set_query_only(&self, on: bool) -> Result<(), StoreError>;
}

/// A client's key for retrying a submission safely (`Idempotency-Key`), and the digest of the
/// request it came with; kept with the job, unique per owner.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Idempotency {
    pub key: String,
    pub request_sha256: String,
}

/// What `insert_idempotent` did.
#[derive(Debug, Clone)]
pub enum Inserted {
    New(JobRecord),
    /// The owner's job that already has the key, and the request digest stored with it.
    Existing {
        job: JobRecord,
        request_sha256: String,
    },
}

/// The body of a `state` event.
pub(crate) fn state_event(to: JobState, phase: Phase, reason: Option<&str>) -> Value {
    let mut data = json!({"state": to.as_str(), "phase": phase.as_str()});
    if let Some(reason) = reason {
        data["reason"] = json!(reason);
    }
    data
}

/// The body of the `end` event of a job that reached the terminal state `to`.
pub(crate) fn end_event(to: JobState, error: Option<&JobError>) -> Value {
    let mut end = json!({"state": to.as_str()});
    if let Some(e) = error {
        end["error"] = json!(e);
    }
    end
}

/// The body of a `progress` event.
pub(crate) fn progress_event(p: &Progress, eta_secs: Option<f64>) -> Value {
    // f32 -> shortest decimal -> f64, so events show 0.14 rather than 0.14000000059604645.
    let losses: serde_json::Map<String, Value> = finite_losses(&p.losses)
        .into_iter()
        .map(|(k, v)| (k, json!(v.to_string().parse::<f64>().unwrap_or(v as f64))))
        .collect();
    json!({"phase": p.phase, "iteration": p.iteration, "total": p.total,
           "losses": losses, "eta_seconds": eta_secs})
}

/// JSON has no NaN or infinity: such loss values are dropped rather than breaking the body.
pub(crate) fn finite_losses(l: &BTreeMap<String, f32>) -> BTreeMap<String, f32> {
    l.iter()
        .filter(|(_, v)| v.is_finite())
        .map(|(k, v)| (k.clone(), *v))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::without_paths;

    #[test]
    fn server_paths_are_cut_to_their_file_name() {
        assert_eq!(
            without_paths("reading /srv/data/jobs/4b0c/inputs/target0: No such file (os error 2)"),
            "reading target0: No such file (os error 2)"
        );
        assert_eq!(
            without_paths("opening `/var/lib/mt/jobs.sqlite3`, then (/a/b)"),
            "opening `jobs.sqlite3`, then (b)"
        );
        // Not paths: ratios, a lone slash, relative names.
        assert_eq!(
            without_paths("lr 1/2 and / and a/b"),
            "lr 1/2 and / and a/b"
        );
    }
}
