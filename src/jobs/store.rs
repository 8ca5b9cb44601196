//! Persistence of jobs and their events: the store interface the job system uses
//! (`JobStore`), the types both stores share, and the embedded SQLite store (WAL), with state
//! changes checked and atomic. The shared PostgreSQL store is `jobs/pg.rs`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use anyhow::Context;
use rusqlite::{params, Connection, OptionalExtension, Row};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::watch;

use super::state::{IllegalTransition, JobState};
use crate::error_code::ErrorCode;
use crate::job::{Phase, Progress, ResolvedSpec, ResultFile};

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq           INTEGER PRIMARY KEY AUTOINCREMENT,
    id            TEXT NOT NULL UNIQUE,
    state         TEXT NOT NULL,
    phase         TEXT NOT NULL,
    iteration     INTEGER NOT NULL DEFAULT 0,
    total         INTEGER NOT NULL DEFAULT 0,
    losses        TEXT NOT NULL DEFAULT '{}',
    eta_secs      REAL,
    spec          TEXT NOT NULL,
    error_code    TEXT,
    error_message TEXT,
    files         TEXT NOT NULL DEFAULT '[]',
    summary       TEXT,
    attempts      INTEGER NOT NULL DEFAULT 0,
    created_ms    INTEGER NOT NULL,
    started_ms    INTEGER,
    finished_ms   INTEGER,
    updated_ms    INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs(state, seq);
-- AUTOINCREMENT: event ids are never reused, even after deletes, so a client's Last-Event-ID
-- can never point at someone else's event.
CREATE TABLE IF NOT EXISTS events (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id     TEXT NOT NULL,
    kind       TEXT NOT NULL,
    data       TEXT NOT NULL,
    created_ms INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_job ON events(job_id, id);
";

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

    fn parse(s: &str) -> EventKind {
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

/// What the job system asks of its store, implemented by the embedded SQLite store (`Store`)
/// and the shared PostgreSQL one (`jobs::pg::PgStore`). Calls block the calling thread for
/// one short query or transaction.
pub trait JobStore: Send + Sync {
    /// Insert a new queued job and its first event.
    fn insert(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
    ) -> Result<JobRecord, StoreError>;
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
    /// Make every write fail or work again: a storage-fault drill for tests and operators.
    #[doc(hidden)]
    fn set_query_only(&self, on: bool) -> Result<(), StoreError>;
}

impl JobStore for Store {
    fn insert(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
    ) -> Result<JobRecord, StoreError> {
        Store::insert(self, id, spec, owner)
    }
    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        Store::get(self, id)
    }
    fn list(
        &self,
        state: Option<JobState>,
        owner: Option<&str>,
        before_seq: Option<i64>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        Store::list(self, state, owner, before_seq, limit)
    }
    fn transition(
        &self,
        id: &str,
        to: JobState,
        update: TransitionUpdate,
    ) -> Result<JobRecord, StoreError> {
        Store::transition(self, id, to, update)
    }
    fn progress(
        &self,
        id: &str,
        p: &Progress,
        eta_secs: Option<f64>,
        event: bool,
    ) -> Result<bool, StoreError> {
        Store::progress(self, id, p, eta_secs, event)
    }
    fn insert_idempotent(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: &Idempotency,
    ) -> Result<Inserted, StoreError> {
        Store::insert_idempotent(self, id, spec, owner, idem)
    }
    fn find_idempotent(
        &self,
        owner: Option<&str>,
        key: &str,
    ) -> Result<Option<(JobRecord, String)>, StoreError> {
        Store::find_idempotent(self, owner, key)
    }
    fn event_if_running(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
        Store::event_if_running(self, id, kind, data)
    }
    fn event(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
        Store::event(self, id, kind, data)
    }
    fn events_after(
        &self,
        job_id: &str,
        after: i64,
        limit: u32,
    ) -> Result<Vec<EventRecord>, StoreError> {
        Store::events_after(self, job_id, after, limit)
    }
    fn recover(&self) -> Result<Vec<String>, StoreError> {
        Store::recover(self)
    }
    fn expired(&self, before_ms: i64) -> Result<Vec<String>, StoreError> {
        Store::expired(self, before_ms)
    }
    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        Store::delete(self, id)
    }
    fn subscribe(&self) -> watch::Receiver<i64> {
        Store::subscribe(self)
    }
    fn set_query_only(&self, on: bool) -> Result<(), StoreError> {
        Store::set_query_only(self, on)
    }
}

/// The job database. Queries are short and indexed, so one connection behind a mutex is plenty;
/// event appends notify `subscribe()`rs after their transaction committed.
pub struct Store {
    conn: Mutex<Connection>,
    last_event: watch::Sender<i64>,
}

impl Store {
    pub fn open(path: &Path) -> anyhow::Result<Store> {
        let conn = Connection::open(path)
            .with_context(|| format!("opening the job database {}", path.display()))?;
        // WAL: readers never wait for the writer, and a kill -9 loses at most the transaction in
        // flight. NORMAL sync is durable against process crashes (power loss may drop the last
        // commits, which only costs a re-run of some iterations).
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        conn.execute_batch(SCHEMA)
            .context("creating the job tables")?;
        // Databases from before API keys have no owner column: their jobs belong to no key
        // (only admin keys see them).
        let has_owner: bool = conn
            .prepare("SELECT 1 FROM pragma_table_info('jobs') WHERE name = 'owner'")?
            .exists([])?;
        if !has_owner {
            conn.execute_batch("ALTER TABLE jobs ADD COLUMN owner TEXT")
                .context("adding the owner column")?;
        }
        add_idempotency_columns(&conn)?;
        let last: i64 =
            conn.query_row("SELECT COALESCE(MAX(id), 0) FROM events", [], |r| r.get(0))?;
        Ok(Store {
            conn: Mutex::new(conn),
            last_event: watch::channel(last).0,
        })
    }

    /// Make every write fail (SQLite `query_only`) or work again: a storage-fault drill for
    /// tests and operators, with the same errors a full or read-only disk gives.
    #[doc(hidden)]
    pub fn set_query_only(&self, on: bool) -> Result<(), StoreError> {
        self.conn().pragma_update(None, "query_only", on)?;
        Ok(())
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent (transactions roll
        // back), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Receives the id of the latest event whenever one is appended (for SSE streams).
    pub fn subscribe(&self) -> watch::Receiver<i64> {
        self.last_event.subscribe()
    }

    fn notify(&self, id: Option<i64>) {
        if let Some(id) = id {
            self.last_event.send_if_modified(|v| {
                if id > *v {
                    *v = id;
                    true
                } else {
                    false
                }
            });
        }
    }

    /// Insert a new queued job and its first event.
    pub fn insert(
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

    /// `insert` under an idempotency key: when `owner` already has a job with `idem.key`, that
    /// job is returned (with the request digest it was stored with) and nothing is inserted. The
    /// check and the insert are one transaction, so two racing submissions get one job.
    pub fn insert_idempotent(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: &Idempotency,
    ) -> Result<Inserted, StoreError> {
        self.insert_with(id, spec, owner, Some(idem))
    }

    /// The job `owner` submitted with the idempotency key `key`, and the request digest it was
    /// stored with.
    pub fn find_idempotent(
        &self,
        owner: Option<&str>,
        key: &str,
    ) -> Result<Option<(JobRecord, String)>, StoreError> {
        let conn = self.conn();
        let found: Option<(String, String)> = conn
            .query_row(IDEMPOTENT_LOOKUP, params![owner, key], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .optional()?;
        drop(conn);
        let Some((id, digest)) = found else {
            return Ok(None);
        };
        Ok(self.get(&id)?.map(|rec| (rec, digest)))
    }

    fn insert_with(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: Option<&Idempotency>,
    ) -> Result<Inserted, StoreError> {
        let now = now_ms();
        let spec_json = serde_json::to_string(spec).map_err(anyhow::Error::from)?;
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        if let Some(idem) = idem {
            let found: Option<(String, String)> = tx
                .query_row(IDEMPOTENT_LOOKUP, params![owner, idem.key], |r| {
                    Ok((r.get(0)?, r.get(1)?))
                })
                .optional()?;
            if let Some((existing, digest)) = found {
                drop(tx);
                drop(conn);
                let job = self
                    .get(&existing)?
                    .ok_or_else(|| StoreError::NotFound(existing.clone()))?;
                return Ok(Inserted::Existing {
                    job,
                    request_sha256: digest,
                });
            }
        }
        tx.execute(
            "INSERT INTO jobs (id, state, phase, spec, created_ms, updated_ms, owner, idempotency_key, request_sha256) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?5, ?6, ?7, ?8)",
            params![
                id,
                JobState::Queued.as_str(),
                Phase::Queued.as_str(),
                spec_json,
                now,
                owner,
                idem.map(|i| &i.key),
                idem.map(|i| &i.request_sha256)
            ],
        )?;
        let ev = append(
            &tx,
            id,
            EventKind::State,
            json!({"state": "queued", "phase": "queued"}),
            now,
        )?;
        tx.commit()?;
        drop(conn);
        self.notify(Some(ev));
        let rec = self
            .get(id)?
            .ok_or_else(|| StoreError::NotFound(id.into()))?;
        Ok(Inserted::New(rec))
    }

    pub fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let conn = self.conn();
        let rec = conn
            .query_row(
                &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
                [id],
                from_row,
            )
            .optional()?;
        rec.transpose().map_err(StoreError::Db)
    }

    /// Jobs newest first, optionally of one state and one owner, strictly older than
    /// `before_seq`.
    pub fn list(
        &self,
        state: Option<JobState>,
        owner: Option<&str>,
        before_seq: Option<i64>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM jobs WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR seq < ?2) \
             AND (?4 IS NULL OR owner = ?4) ORDER BY seq DESC LIMIT ?3"
        ))?;
        let rows = stmt.query_map(
            params![state.map(|s| s.as_str()), before_seq, limit, owner],
            from_row,
        )?;
        let mut out = Vec::new();
        for r in rows {
            out.push(r??);
        }
        Ok(out)
    }

    /// Change a job's state through `JobState::transition`, atomically with its side fields and
    /// its events (`state`, plus `end` when the new state is terminal).
    pub fn transition(
        &self,
        id: &str,
        to: JobState,
        update: TransitionUpdate,
    ) -> Result<JobRecord, StoreError> {
        let now = now_ms();
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let current: Option<String> = tx
            .query_row("SELECT state FROM jobs WHERE id = ?1", [id], |r| r.get(0))
            .optional()?;
        let current = current.ok_or_else(|| StoreError::NotFound(id.into()))?;
        let from = JobState::parse(&current)
            .ok_or_else(|| anyhow::anyhow!("unknown state `{current}` in the database"))?;
        from.transition(to)?;

        let phase = update.phase.unwrap_or(match to {
            JobState::Queued => Phase::Queued,
            JobState::Succeeded => Phase::Done,
            _ => {
                let p: String =
                    tx.query_row("SELECT phase FROM jobs WHERE id = ?1", [id], |r| r.get(0))?;
                Phase::parse(&p).unwrap_or(Phase::Queued)
            }
        });
        tx.execute(
            "UPDATE jobs SET state = ?2, phase = ?3, updated_ms = ?4,
                 started_ms = CASE WHEN ?2 = 'running' THEN ?4 ELSE started_ms END,
                 attempts = attempts + CASE WHEN ?2 = 'running' THEN 1 ELSE 0 END,
                 finished_ms = CASE WHEN ?5 THEN ?4 ELSE finished_ms END,
                 eta_secs = CASE WHEN ?5 THEN NULL ELSE eta_secs END,
                 iteration = CASE WHEN ?2 = 'succeeded' THEN total ELSE iteration END
             WHERE id = ?1",
            params![id, to.as_str(), phase.as_str(), now, to.is_terminal()],
        )?;
        if let Some(e) = &update.error {
            tx.execute(
                "UPDATE jobs SET error_code = ?2, error_message = ?3 WHERE id = ?1",
                params![id, e.code, e.message],
            )?;
        }
        if let Some(files) = &update.files {
            let files = serde_json::to_string(files).map_err(anyhow::Error::from)?;
            tx.execute(
                "UPDATE jobs SET files = ?2 WHERE id = ?1",
                params![id, files],
            )?;
        }
        if let Some(summary) = &update.summary {
            tx.execute(
                "UPDATE jobs SET summary = ?2 WHERE id = ?1",
                params![id, summary.to_string()],
            )?;
        }
        let data = state_event(to, phase, update.reason.as_deref());
        let mut last = append(&tx, id, EventKind::State, data, now)?;
        if to.is_terminal() {
            let end = end_event(to, update.error.as_ref());
            last = append(&tx, id, EventKind::End, end, now)?;
        }
        tx.commit()?;
        drop(conn);
        self.notify(Some(last));
        self.get(id)?.ok_or_else(|| StoreError::NotFound(id.into()))
    }

    /// Record progress of a running job; with `event`, also append a progress event. Returns
    /// false (and writes nothing) when the job is no longer running, e.g. just canceled.
    pub fn progress(
        &self,
        id: &str,
        p: &Progress,
        eta_secs: Option<f64>,
        event: bool,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let losses =
            serde_json::to_string(&finite_losses(&p.losses)).map_err(anyhow::Error::from)?;
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let n = tx.execute(
            // A report without losses (e.g. while writing outputs) keeps the last ones shown.
            "UPDATE jobs SET phase = ?2, iteration = ?3, total = ?4, eta_secs = ?6, updated_ms = ?7,
                 losses = CASE WHEN ?5 = '{}' THEN losses ELSE ?5 END
             WHERE id = ?1 AND state = 'running'",
            params![id, p.phase.as_str(), p.iteration, p.total, losses, eta_secs, now],
        )?;
        let mut ev = None;
        if n == 1 && event {
            let data = progress_event(p, eta_secs);
            ev = Some(append(&tx, id, EventKind::Progress, data, now)?);
        }
        tx.commit()?;
        drop(conn);
        self.notify(ev);
        Ok(n == 1)
    }

    /// Append an event with no state change (previews), only while the job runs.
    pub fn event_if_running(
        &self,
        id: &str,
        kind: EventKind,
        data: Value,
    ) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let running: Option<i64> = tx
            .query_row(
                "SELECT 1 FROM jobs WHERE id = ?1 AND state = 'running'",
                [id],
                |r| r.get(0),
            )
            .optional()?;
        let ev = match running {
            Some(_) => Some(append(&tx, id, kind, data, now)?),
            None => None,
        };
        tx.commit()?;
        drop(conn);
        self.notify(ev);
        Ok(ev.is_some())
    }

    /// Append an event to a job in any state (records about the job, such as webhook
    /// deliveries); false when the job does not exist.
    pub fn event(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
        let now = now_ms();
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let exists = tx
            .query_row("SELECT 1 FROM jobs WHERE id = ?1", [id], |_| Ok(()))
            .optional()?
            .is_some();
        let ev = if exists {
            Some(append(&tx, id, kind, data, now)?)
        } else {
            None
        };
        tx.commit()?;
        drop(conn);
        self.notify(ev);
        Ok(ev.is_some())
    }

    /// Events of a job with id greater than `after`, oldest first.
    pub fn events_after(
        &self,
        job_id: &str,
        after: i64,
        limit: u32,
    ) -> Result<Vec<EventRecord>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare(
            "SELECT id, job_id, kind, data, created_ms FROM events WHERE job_id = ?1 AND id > ?2 ORDER BY id LIMIT ?3",
        )?;
        let rows = stmt.query_map(params![job_id, after, limit], |r| {
            let id: i64 = r.get(0)?;
            let job_id: String = r.get(1)?;
            let kind: String = r.get(2)?;
            let data: String = r.get(3)?;
            let created: i64 = r.get(4)?;
            Ok((id, job_id, kind, data, created))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let (id, job_id, kind, data, created) = row?;
            out.push(event_record(id, job_id, &kind, &data, created));
        }
        Ok(out)
    }

    /// Ids of jobs that were queued or running when the server stopped, oldest first. Running
    /// ones are put back to queued here (they resume from their checkpoint).
    pub fn recover(&self) -> Result<Vec<String>, StoreError> {
        let running: Vec<String> = {
            let conn = self.conn();
            let mut stmt =
                conn.prepare("SELECT id FROM jobs WHERE state = 'running' ORDER BY seq")?;
            let ids = stmt
                .query_map([], |r| r.get(0))?
                .collect::<Result<Vec<String>, _>>()?;
            ids
        };
        for id in &running {
            self.transition(
                id,
                JobState::Queued,
                TransitionUpdate {
                    reason: Some(
                        "the server restarted; the job resumes from its checkpoint".into(),
                    ),
                    ..Default::default()
                },
            )?;
        }
        let conn = self.conn();
        let mut stmt = conn.prepare("SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq")?;
        let ids = stmt
            .query_map([], |r| r.get(0))?
            .collect::<Result<Vec<String>, _>>()?;
        Ok(ids)
    }

    /// Terminal jobs that finished before `before_ms`.
    pub fn expired(&self, before_ms: i64) -> Result<Vec<String>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare(
            "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'canceled') AND finished_ms < ?1 ORDER BY seq",
        )?;
        let ids = stmt
            .query_map([before_ms], |r| r.get(0))?
            .collect::<Result<Vec<String>, _>>()?;
        Ok(ids)
    }

    /// Remove a job and its events. The caller removes its files.
    pub fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM events WHERE job_id = ?1", [id])?;
        let n = tx.execute("DELETE FROM jobs WHERE id = ?1", [id])?;
        tx.commit()?;
        Ok(n == 1)
    }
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

/// A stored event as clients see it: `id`, `job_id`, `kind`, `at` and the stored fields.
pub(crate) fn event_record(
    id: i64,
    job_id: String,
    kind: &str,
    data: &str,
    created_ms: i64,
) -> EventRecord {
    let kind = EventKind::parse(kind);
    let mut body =
        json!({"id": id, "job_id": job_id, "kind": kind.as_str(), "at": rfc3339(created_ms)});
    if let (Some(obj), Ok(Value::Object(fields))) =
        (body.as_object_mut(), serde_json::from_str::<Value>(data))
    {
        obj.extend(fields);
    }
    EventRecord {
        id,
        job_id,
        kind,
        data: body,
    }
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

/// Owner and key select at most one job (the unique index `jobs_by_idempotency`).
const IDEMPOTENT_LOOKUP: &str = "SELECT id, request_sha256 FROM jobs \
     WHERE COALESCE(owner, '') = COALESCE(?1, '') AND idempotency_key = ?2";

/// Databases from before idempotency keys get the two columns (NULL: submitted without a key).
fn add_idempotency_columns(conn: &Connection) -> anyhow::Result<()> {
    let has: bool = conn
        .prepare("SELECT 1 FROM pragma_table_info('jobs') WHERE name = 'idempotency_key'")?
        .exists([])?;
    if !has {
        conn.execute_batch(
            "ALTER TABLE jobs ADD COLUMN idempotency_key TEXT;
             ALTER TABLE jobs ADD COLUMN request_sha256 TEXT;",
        )
        .context("adding the idempotency columns")?;
    }
    conn.execute_batch(
        "CREATE UNIQUE INDEX IF NOT EXISTS jobs_by_idempotency
             ON jobs(COALESCE(owner, ''), idempotency_key) WHERE idempotency_key IS NOT NULL",
    )
    .context("creating the idempotency index")?;
    Ok(())
}

/// JSON has no NaN or infinity: such loss values are dropped rather than breaking the body.
pub(crate) fn finite_losses(l: &BTreeMap<String, f32>) -> BTreeMap<String, f32> {
    l.iter()
        .filter(|(_, v)| v.is_finite())
        .map(|(k, v)| (k.clone(), *v))
        .collect()
}

fn append(
    tx: &rusqlite::Transaction<'_>,
    job_id: &str,
    kind: EventKind,
    data: Value,
    now: i64,
) -> rusqlite::Result<i64> {
    tx.execute(
        "INSERT INTO events (job_id, kind, data, created_ms) VALUES (?1, ?2, ?3, ?4)",
        params![job_id, kind.as_str(), data.to_string(), now],
    )?;
    Ok(tx.last_insert_rowid())
}

const COLUMNS: &str =
    "seq, id, state, phase, iteration, total, losses, eta_secs, spec, error_code, error_message, \
                       files, summary, attempts, created_ms, started_ms, finished_ms, updated_ms, owner";

/// Row -> record; the outer error is SQLite's, the inner one a column we cannot interpret.
fn from_row(r: &Row<'_>) -> rusqlite::Result<anyhow::Result<JobRecord>> {
    let raw = RawJob {
        seq: r.get(0)?,
        id: r.get(1)?,
        state: r.get(2)?,
        phase: r.get(3)?,
        iteration: r.get(4)?,
        total: r.get(5)?,
        losses: r.get(6)?,
        eta_secs: r.get(7)?,
        spec: r.get(8)?,
        error_code: r.get(9)?,
        error_message: r.get(10)?,
        files: r.get(11)?,
        summary: r.get(12)?,
        attempts: r.get(13)?,
        created_ms: r.get(14)?,
        started_ms: r.get(15)?,
        finished_ms: r.get(16)?,
        updated_ms: r.get(17)?,
        owner: r.get(18)?,
        replica: None,
    };
    Ok(raw.into_record())
}

/// A job row as both databases store it (JSON fields as text).
pub(crate) struct RawJob {
    pub seq: i64,
    pub id: String,
    pub state: String,
    pub phase: String,
    pub iteration: u32,
    pub total: u32,
    pub losses: String,
    pub eta_secs: Option<f64>,
    pub spec: String,
    pub error_code: Option<String>,
    pub error_message: Option<String>,
    pub files: String,
    pub summary: Option<String>,
    pub attempts: u32,
    pub created_ms: i64,
    pub started_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    pub updated_ms: i64,
    pub owner: Option<String>,
    pub replica: Option<String>,
}

impl RawJob {
    pub(crate) fn into_record(self) -> anyhow::Result<JobRecord> {
        let id = self.id;
        let (state, phase) = (self.state, self.phase);
        Ok(JobRecord {
            seq: self.seq,
            state: JobState::parse(&state)
                .with_context(|| format!("job {id}: unknown state `{state}`"))?,
            phase: Phase::parse(&phase)
                .with_context(|| format!("job {id}: unknown phase `{phase}`"))?,
            iteration: self.iteration,
            total: self.total,
            losses: serde_json::from_str(&self.losses)
                .with_context(|| format!("job {id}: losses"))?,
            eta_secs: self.eta_secs,
            spec: serde_json::from_str(&self.spec).with_context(|| format!("job {id}: spec"))?,
            error: self.error_code.map(|code| JobError {
                code,
                message: self.error_message.unwrap_or_default(),
            }),
            files: serde_json::from_str(&self.files).with_context(|| format!("job {id}: files"))?,
            summary: self.summary.and_then(|s| serde_json::from_str(&s).ok()),
            attempts: self.attempts,
            created_ms: self.created_ms,
            started_ms: self.started_ms,
            finished_ms: self.finished_ms,
            updated_ms: self.updated_ms,
            owner: self.owner,
            replica: self.replica,
            id,
        })
    }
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
