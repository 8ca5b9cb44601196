//! The embedded store: SQLite in the data folder (WAL), one server's jobs and events, with
//! state changes checked and atomic.

use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use anyhow::Context;
use rusqlite::{params, Connection, OptionalExtension, Row};
use serde_json::{json, Value};
use tokio::sync::watch;

use super::rows::{event_record, RawJob};
use super::{
    end_event, finite_losses, now_ms, progress_event, state_event, webhook_kinds, EventKind,
    EventRecord, Idempotency, Inserted, JobRecord, JobStore, StoreError, TransitionUpdate,
};
use crate::job::{Phase, Progress, ResolvedSpec};

mod outbox;
use crate::service::state::JobState;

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
-- The webhook of a job (`events`: the kinds it gets, as ',state,end,').
CREATE TABLE IF NOT EXISTS job_webhooks (
    job_id TEXT PRIMARY KEY,
    url    TEXT NOT NULL,
    events TEXT NOT NULL
);
-- Deliveries not yet made (`outbox.rs`), one per event, claimed under a lease.
CREATE TABLE IF NOT EXISTS webhook_outbox (
    event_id       INTEGER PRIMARY KEY,
    job_id         TEXT NOT NULL,
    url            TEXT NOT NULL,
    attempts       INTEGER NOT NULL DEFAULT 0,
    due_ms         INTEGER NOT NULL,
    lease_owner    TEXT,
    lease_until_ms INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS webhook_outbox_by_job ON webhook_outbox(job_id, event_id);
";

/// The job database. Queries are short and indexed, so one connection behind a mutex is plenty;
/// event appends notify `subscribe()`rs after their transaction committed.
pub struct SqliteStore {
    conn: Mutex<Connection>,
    last_event: watch::Sender<i64>,
}

impl SqliteStore {
    pub fn open(path: &Path) -> anyhow::Result<SqliteStore> {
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
        Ok(SqliteStore {
            conn: Mutex::new(conn),
            last_event: watch::channel(last).0,
        })
    }

    fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave SQLite inconsistent (transactions roll
        // back), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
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
}

impl JobStore for SqliteStore {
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
        if let Some((url, kinds)) = webhook_kinds(spec) {
            tx.execute(
                "INSERT INTO job_webhooks (job_id, url, events) VALUES (?1, ?2, ?3)",
                params![id, url, kinds],
            )?;
        }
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

    fn check_writable(&self) -> Result<(), StoreError> {
        self.conn()
            .execute("UPDATE jobs SET updated_ms = updated_ms WHERE 0 = 1", [])?;
        Ok(())
    }

    fn set_query_only(&self, on: bool) -> Result<(), StoreError> {
        self.conn().pragma_update(None, "query_only", on)?;
        Ok(())
    }

    fn subscribe(&self) -> watch::Receiver<i64> {
        self.last_event.subscribe()
    }

    fn find_idempotent(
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

    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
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

    fn list(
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

    fn transition(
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

    fn progress(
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

    fn event_if_running(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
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

    fn event(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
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

    fn events_after(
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

    fn recover(&self) -> Result<Vec<String>, StoreError> {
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

    fn expired(&self, before_ms: i64) -> Result<Vec<String>, StoreError> {
        let conn = self.conn();
        let mut stmt = conn.prepare(
            "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'canceled') AND finished_ms < ?1 ORDER BY seq",
        )?;
        let ids = stmt
            .query_map([before_ms], |r| r.get(0))?
            .collect::<Result<Vec<String>, _>>()?;
        Ok(ids)
    }

    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        tx.execute("DELETE FROM events WHERE job_id = ?1", [id])?;
        tx.execute("DELETE FROM webhook_outbox WHERE job_id = ?1", [id])?;
        tx.execute("DELETE FROM job_webhooks WHERE job_id = ?1", [id])?;
        let n = tx.execute("DELETE FROM jobs WHERE id = ?1", [id])?;
        tx.commit()?;
        Ok(n == 1)
    }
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

/// Append an event, and queue its webhook delivery when the job's webhook asks for its kind.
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
    let id = tx.last_insert_rowid();
    tx.execute(
        "INSERT INTO webhook_outbox (event_id, job_id, url, due_ms) \
         SELECT ?1, job_id, url, ?2 FROM job_webhooks WHERE job_id = ?3 AND instr(events, ?4) > 0",
        params![id, now, job_id, format!(",{},", kind.as_str())],
    )?;
    Ok(id)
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
