//! The shared store: PostgreSQL holds the jobs, their events and the queue, so that several
//! replicas serve and run the same jobs. A replica claims the oldest queued job with
//! `FOR UPDATE SKIP LOCKED` and holds a lease on it (`lease_owner`, `lease_until`, in database
//! time) that its heartbeat renews; a running job whose lease expired (its replica died) is
//! claimed the same way by any replica, which resumes it from its checkpoint. Every change a
//! worker makes to its running job is fenced by the lease, so a replica that lost a job can no
//! longer write to it. Event appends `NOTIFY`, which wakes event streams and idle workers on
//! every replica (with a poll as the fallback).

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use futures::StreamExt;
use serde_json::Value;
use tokio::sync::watch;
use tokio_postgres::{AsyncMessage, Client, NoTls, Row, Transaction};
use tokio_util::sync::CancellationToken;

use super::rows::{event_record, RawJob};
use super::{
    end_event, finite_losses, now_ms, progress_event, state_event, webhook_kinds, EventKind,
    EventRecord, Idempotency, Inserted, JobRecord, JobStore, StoreError, TransitionUpdate,
};
use crate::job::{Phase, Progress, ResolvedSpec};
use crate::service::bridge::Bridge;
use crate::service::state::JobState;

mod lease;
mod outbox;

pub(crate) use lease::Bell;
pub use lease::{Claim, MAX_TAKEOVERS};

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq           BIGSERIAL PRIMARY KEY,
    id            TEXT NOT NULL UNIQUE,
    state         TEXT NOT NULL,
    phase         TEXT NOT NULL,
    iteration     BIGINT NOT NULL DEFAULT 0,
    total         BIGINT NOT NULL DEFAULT 0,
    losses        TEXT NOT NULL DEFAULT '{}',
    eta_secs      DOUBLE PRECISION,
    spec          TEXT NOT NULL,
    error_code    TEXT,
    error_message TEXT,
    files         TEXT NOT NULL DEFAULT '[]',
    summary       TEXT,
    attempts      INTEGER NOT NULL DEFAULT 0,
    created_ms    BIGINT NOT NULL,
    started_ms    BIGINT,
    finished_ms   BIGINT,
    updated_ms    BIGINT NOT NULL,
    owner         TEXT,
    -- The replica of the latest attempt, and the lease of a running job.
    replica       TEXT,
    lease_owner   TEXT,
    lease_until   TIMESTAMPTZ,
    -- Times the job was taken over from a replica that stopped while running it.
    takeovers     INTEGER NOT NULL DEFAULT 0,
    -- The client's Idempotency-Key and the digest of the request it came with.
    idempotency_key TEXT,
    request_sha256  TEXT
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs(state, seq);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_by_idempotency
    ON jobs(COALESCE(owner, ''), idempotency_key) WHERE idempotency_key IS NOT NULL;
CREATE TABLE IF NOT EXISTS events (
    id         BIGSERIAL PRIMARY KEY,
    job_id     TEXT NOT NULL,
    kind       TEXT NOT NULL,
    data       TEXT NOT NULL,
    created_ms BIGINT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_by_job ON events(job_id, id);
-- The webhook of a job (`events`: the kinds it gets, as ',state,end,').
CREATE TABLE IF NOT EXISTS job_webhooks (
    job_id TEXT PRIMARY KEY,
    url    TEXT NOT NULL,
    events TEXT NOT NULL
);
-- Deliveries not yet made (`outbox.rs`), one per event, claimed by a replica under a lease.
CREATE TABLE IF NOT EXISTS webhook_outbox (
    event_id       BIGINT PRIMARY KEY,
    job_id         TEXT NOT NULL,
    url            TEXT NOT NULL,
    attempts       INTEGER NOT NULL DEFAULT 0,
    due_ms         BIGINT NOT NULL,
    lease_owner    TEXT,
    lease_until_ms BIGINT NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS webhook_outbox_by_job ON webhook_outbox(job_id, event_id);
";

/// Replicas starting together create the tables one at a time under this advisory lock
/// (concurrent `CREATE TABLE IF NOT EXISTS` can fail on the type catalogue).
const SCHEMA_LOCK: i64 = 0x6d74_7363_6865_6d61;

const COLUMNS: &str =
    "seq, id, state, phase, iteration, total, losses, eta_secs, spec, error_code, error_message, \
     files, summary, attempts, created_ms, started_ms, finished_ms, updated_ms, owner, replica";

/// How often event streams and idle workers look at the database when no notification came
/// (the listening connection was lost, or a lease expired, which notifies nobody).
const POLL: Duration = Duration::from_secs(1);

type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

fn db(e: tokio_postgres::Error) -> StoreError {
    StoreError::Db(anyhow::Error::new(e).context("PostgreSQL"))
}

/// The one query connection of a replica, opened again when it was closed (the server
/// restarted, the network broke). One connection is plenty: queries are short and indexed.
struct Conn {
    url: String,
    client: tokio::sync::Mutex<Option<Client>>,
}

async fn connect(url: &str) -> Result<Client, tokio_postgres::Error> {
    let (client, conn) = tokio_postgres::connect(url, NoTls).await?;
    tokio::spawn(async move {
        if let Err(e) = conn.await {
            tracing::warn!("PostgreSQL connection lost: {e}");
        }
    });
    Ok(client)
}

impl Conn {
    async fn with<T>(
        &self,
        f: impl for<'c> FnOnce(&'c mut Client) -> BoxFuture<'c, Result<T, StoreError>>,
    ) -> Result<T, StoreError> {
        let mut g = self.client.lock().await;
        if g.as_ref().is_none_or(|c| c.is_closed()) {
            *g = None;
            *g = Some(connect(&self.url).await.map_err(db)?);
        }
        let client = g.as_mut().expect("connected above");
        f(client).await
    }
}

pub struct PgStore {
    bridge: Arc<Bridge>,
    conn: Arc<Conn>,
    replica: String,
    lease: Duration,
    last_event: Arc<watch::Sender<i64>>,
    bell: Arc<Bell>,
    stop: CancellationToken,
}

impl PgStore {
    /// Connect, create the tables if needed, and start listening for notifications.
    pub fn open(
        url: &str,
        replica: &str,
        lease: Duration,
        bridge: Arc<Bridge>,
    ) -> anyhow::Result<Arc<PgStore>> {
        let conn = Arc::new(Conn {
            url: url.to_string(),
            client: tokio::sync::Mutex::new(None),
        });
        let c = conn.clone();
        let last: i64 = bridge
            .wait(async move {
                c.with(|client| {
                    Box::pin(async move {
                        let tx = client.transaction().await.map_err(db)?;
                        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&SCHEMA_LOCK])
                            .await
                            .map_err(db)?;
                        tx.batch_execute(SCHEMA).await.map_err(db)?;
                        tx.commit().await.map_err(db)?;
                        let row = client
                            .query_one("SELECT COALESCE(MAX(id), 0) FROM events", &[])
                            .await
                            .map_err(db)?;
                        Ok(row.get::<_, i64>(0))
                    })
                })
                .await
            })
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("opening the job database {}", redact(url)))?;
        let store = Arc::new(PgStore {
            bridge,
            conn,
            replica: replica.to_string(),
            lease,
            last_event: Arc::new(watch::channel(last).0),
            bell: Arc::new(Bell::default()),
            stop: CancellationToken::new(),
        });
        store.bridge.handle().spawn(listen(
            url.to_string(),
            store.last_event.clone(),
            store.bell.clone(),
            store.stop.clone(),
        ));
        store.bridge.handle().spawn(poll_events(
            store.conn.clone(),
            store.last_event.clone(),
            store.stop.clone(),
        ));
        Ok(store)
    }

    pub fn replica(&self) -> &str {
        &self.replica
    }

    pub fn lease(&self) -> Duration {
        self.lease
    }

    pub(crate) fn bell(&self) -> &Bell {
        &self.bell
    }

    fn call<T: Send + 'static>(
        &self,
        f: impl for<'c> FnOnce(&'c mut Client) -> BoxFuture<'c, Result<T, StoreError>> + Send + 'static,
    ) -> Result<T, StoreError> {
        let conn = self.conn.clone();
        self.bridge.wait(async move { conn.with(f).await })
    }

    fn lease_ms(&self) -> f64 {
        self.lease.as_secs_f64() * 1000.0
    }
}

impl Drop for PgStore {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

fn parse_state(s: &str) -> Result<JobState, StoreError> {
    JobState::parse(s)
        .ok_or_else(|| StoreError::Db(anyhow::anyhow!("unknown state `{s}` in the database")))
}

/// The URL without its password, for messages.
fn redact(url: &str) -> String {
    match url.split_once("://") {
        Some((scheme, rest)) => match rest.rsplit_once('@') {
            Some((_, host)) => format!("{scheme}://…@{host}"),
            None => url.to_string(),
        },
        None => "(the --store URL)".to_string(),
    }
}

/// Append an event, queue its webhook delivery when the job's webhook asks for its kind, and
/// notify every replica (delivered at commit). The job's row is locked by
/// the caller's transaction, so one job's event ids grow in commit order and a stream reading
/// past the last id it saw never skips one.
async fn append(
    tx: &Transaction<'_>,
    job_id: &str,
    kind: EventKind,
    data: Value,
    now: i64,
) -> Result<i64, StoreError> {
    let row = tx
        .query_one(
            "INSERT INTO events (job_id, kind, data, created_ms) VALUES ($1, $2, $3, $4) RETURNING id",
            &[&job_id, &kind.as_str(), &data.to_string(), &now],
        )
        .await
        .map_err(db)?;
    let id: i64 = row.get(0);
    tx.execute(
        "INSERT INTO webhook_outbox (event_id, job_id, url, due_ms)
         SELECT $1, job_id, url, $2 FROM job_webhooks WHERE job_id = $3 AND strpos(events, $4) > 0",
        &[&id, &now, &job_id, &format!(",{},", kind.as_str())],
    )
    .await
    .map_err(db)?;
    tx.execute("SELECT pg_notify('mt_events', $1)", &[&id.to_string()])
        .await
        .map_err(db)?;
    Ok(id)
}

fn raw(r: &Row) -> RawJob {
    RawJob {
        seq: r.get(0),
        id: r.get(1),
        state: r.get(2),
        phase: r.get(3),
        iteration: r.get::<_, i64>(4) as u32,
        total: r.get::<_, i64>(5) as u32,
        losses: r.get(6),
        eta_secs: r.get(7),
        spec: r.get(8),
        error_code: r.get(9),
        error_message: r.get(10),
        files: r.get(11),
        summary: r.get(12),
        attempts: r.get::<_, i32>(13) as u32,
        created_ms: r.get(14),
        started_ms: r.get(15),
        finished_ms: r.get(16),
        updated_ms: r.get(17),
        owner: r.get(18),
        replica: r.get(19),
    }
}

async fn get_job(c: &Client, id: &str) -> Result<Option<JobRecord>, StoreError> {
    let row = c
        .query_opt(&format!("SELECT {COLUMNS} FROM jobs WHERE id = $1"), &[&id])
        .await
        .map_err(db)?;
    row.map(|r| raw(&r).into_record().map_err(StoreError::Db))
        .transpose()
}

/// Owner and key select at most one job (the unique index `jobs_by_idempotency`).
const IDEMPOTENT_LOOKUP: &str = "SELECT id, request_sha256 FROM jobs \
     WHERE COALESCE(owner, '') = COALESCE($1::text, '') AND idempotency_key = $2::text";

impl JobStore for PgStore {
    fn insert_with(
        &self,
        id: &str,
        spec: &ResolvedSpec,
        owner: Option<&str>,
        idem: Option<&Idempotency>,
    ) -> Result<Inserted, StoreError> {
        let spec_json = serde_json::to_string(spec).map_err(anyhow::Error::from)?;
        let webhook = webhook_kinds(spec);
        let (id, owner) = (id.to_string(), owner.map(str::to_string));
        let (key, digest) = (
            idem.map(|i| i.key.clone()),
            idem.map(|i| i.request_sha256.clone()),
        );
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                if key.is_some() {
                    // Submissions with one key on several replicas: one at a time.
                    tx.execute(
                        "SELECT pg_advisory_xact_lock(hashtext(COALESCE($1::text, '') || '/' || $2::text))",
                        &[&owner, &key],
                    )
                    .await
                    .map_err(db)?;
                    let found = tx
                        .query_opt(IDEMPOTENT_LOOKUP, &[&owner, &key])
                        .await
                        .map_err(db)?;
                    if let Some(row) = found {
                        let existing: String = row.get(0);
                        let request_sha256: Option<String> = row.get(1);
                        drop(tx);
                        let job = get_job(c, &existing)
                            .await?
                            .ok_or_else(|| StoreError::NotFound(existing.clone()))?;
                        return Ok(Inserted::Existing {
                            job,
                            request_sha256: request_sha256.unwrap_or_default(),
                        });
                    }
                }
                tx.execute(
                    "INSERT INTO jobs (id, state, phase, spec, created_ms, updated_ms, owner,
                                       idempotency_key, request_sha256)
                     VALUES ($1, 'queued', 'queued', $2, $3, $3, $4, $5, $6)",
                    &[&id, &spec_json, &now, &owner, &key, &digest],
                )
                .await
                .map_err(db)?;
                if let Some((url, kinds)) = &webhook {
                    tx.execute(
                        "INSERT INTO job_webhooks (job_id, url, events) VALUES ($1, $2, $3)",
                        &[&id, url, kinds],
                    )
                    .await
                    .map_err(db)?;
                }
                let data = state_event(JobState::Queued, Phase::Queued, None);
                append(&tx, &id, EventKind::State, data, now).await?;
                tx.batch_execute("NOTIFY mt_jobs").await.map_err(db)?;
                tx.commit().await.map_err(db)?;
                let rec = get_job(c, &id)
                    .await?
                    .ok_or_else(|| StoreError::NotFound(id.clone()))?;
                Ok(Inserted::New(rec))
            })
        })
    }

    fn find_idempotent(
        &self,
        owner: Option<&str>,
        key: &str,
    ) -> Result<Option<(JobRecord, String)>, StoreError> {
        let (owner, key) = (owner.map(str::to_string), key.to_string());
        self.call(move |c| {
            Box::pin(async move {
                let Some(row) = c
                    .query_opt(IDEMPOTENT_LOOKUP, &[&owner, &key])
                    .await
                    .map_err(db)?
                else {
                    return Ok(None);
                };
                let id: String = row.get(0);
                let digest: Option<String> = row.get(1);
                Ok(get_job(c, &id)
                    .await?
                    .map(|rec| (rec, digest.unwrap_or_default())))
            })
        })
    }

    fn event(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
        let id = id.to_string();
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                let exists = tx
                    .query_opt("SELECT 1 FROM jobs WHERE id = $1 FOR UPDATE", &[&id])
                    .await
                    .map_err(db)?
                    .is_some();
                if exists {
                    append(&tx, &id, kind, data, now).await?;
                }
                tx.commit().await.map_err(db)?;
                Ok(exists)
            })
        })
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let id = id.to_string();
        self.call(move |c| Box::pin(async move { get_job(c, &id).await }))
    }

    fn list(
        &self,
        state: Option<JobState>,
        owner: Option<&str>,
        before_seq: Option<i64>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        let state = state.map(|s| s.as_str().to_string());
        let owner = owner.map(str::to_string);
        self.call(move |c| {
            Box::pin(async move {
                let rows = c
                    .query(
                        &format!(
                            "SELECT {COLUMNS} FROM jobs WHERE ($1::text IS NULL OR state = $1)
                             AND ($2::bigint IS NULL OR seq < $2) AND ($4::text IS NULL OR owner = $4)
                             ORDER BY seq DESC LIMIT $3"
                        ),
                        &[&state, &before_seq, &(limit as i64), &owner],
                    )
                    .await
                    .map_err(db)?;
                rows.iter()
                    .map(|r| raw(r).into_record().map_err(StoreError::Db))
                    .collect()
            })
        })
    }

    fn transition(
        &self,
        id: &str,
        to: JobState,
        update: TransitionUpdate,
    ) -> Result<JobRecord, StoreError> {
        let id = id.to_string();
        let (me, lease) = (self.replica.clone(), self.lease_ms());
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                let row = tx
                    .query_opt(
                        "SELECT state, phase, lease_owner FROM jobs WHERE id = $1 FOR UPDATE",
                        &[&id],
                    )
                    .await
                    .map_err(db)?
                    .ok_or_else(|| StoreError::NotFound(id.clone()))?;
                let from = parse_state(row.get(0))?;
                from.transition(to)?;
                // Only the replica holding a running job's lease may end or re-queue it; a
                // cancel comes from any replica.
                let lease_owner: Option<String> = row.get(2);
                if from == JobState::Running
                    && to != JobState::Canceled
                    && lease_owner.as_deref() != Some(me.as_str())
                {
                    return Err(StoreError::LeaseLost(id));
                }
                let current: String = row.get(1);
                let phase = update.phase.unwrap_or(match to {
                    JobState::Queued => Phase::Queued,
                    JobState::Succeeded => Phase::Done,
                    _ => Phase::parse(&current).unwrap_or(Phase::Queued),
                });
                let running = to == JobState::Running;
                tx.execute(
                    "UPDATE jobs SET state = $2, phase = $3, updated_ms = $4,
                         started_ms = CASE WHEN $6 THEN $4 ELSE started_ms END,
                         attempts = attempts + CASE WHEN $6 THEN 1 ELSE 0 END,
                         finished_ms = CASE WHEN $5 THEN $4 ELSE finished_ms END,
                         eta_secs = CASE WHEN $5 THEN NULL ELSE eta_secs END,
                         iteration = CASE WHEN $2 = 'succeeded' THEN total ELSE iteration END,
                         replica = CASE WHEN $6 THEN $7 ELSE replica END,
                         lease_owner = CASE WHEN $6 THEN $7 ELSE NULL END,
                         lease_until = CASE WHEN $6 THEN now() + $8::float8 * interval '1 millisecond' ELSE NULL END
                     WHERE id = $1",
                    &[
                        &id,
                        &to.as_str(),
                        &phase.as_str(),
                        &now,
                        &to.is_terminal(),
                        &running,
                        &me,
                        &lease,
                    ],
                )
                .await
                .map_err(db)?;
                if let Some(e) = &update.error {
                    tx.execute(
                        "UPDATE jobs SET error_code = $2, error_message = $3 WHERE id = $1",
                        &[&id, &e.code, &e.message],
                    )
                    .await
                    .map_err(db)?;
                }
                if let Some(files) = &update.files {
                    let files = serde_json::to_string(files).map_err(anyhow::Error::from)?;
                    tx.execute("UPDATE jobs SET files = $2 WHERE id = $1", &[&id, &files])
                        .await
                        .map_err(db)?;
                }
                if let Some(summary) = &update.summary {
                    tx.execute(
                        "UPDATE jobs SET summary = $2 WHERE id = $1",
                        &[&id, &summary.to_string()],
                    )
                    .await
                    .map_err(db)?;
                }
                let data = state_event(to, phase, update.reason.as_deref());
                append(&tx, &id, EventKind::State, data, now).await?;
                if to.is_terminal() {
                    let end = end_event(to, update.error.as_ref());
                    append(&tx, &id, EventKind::End, end, now).await?;
                }
                if to == JobState::Queued {
                    tx.batch_execute("NOTIFY mt_jobs").await.map_err(db)?;
                }
                tx.commit().await.map_err(db)?;
                get_job(c, &id)
                    .await?
                    .ok_or_else(|| StoreError::NotFound(id.clone()))
            })
        })
    }

    fn progress(
        &self,
        id: &str,
        p: &Progress,
        eta_secs: Option<f64>,
        event: bool,
    ) -> Result<bool, StoreError> {
        let losses =
            serde_json::to_string(&finite_losses(&p.losses)).map_err(anyhow::Error::from)?;
        let data = event.then(|| progress_event(p, eta_secs));
        let (id, me) = (id.to_string(), self.replica.clone());
        let (phase, iteration, total) = (p.phase.as_str(), p.iteration as i64, p.total as i64);
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                // A report without losses (e.g. while writing outputs) keeps the last ones shown.
                let n = tx
                    .execute(
                        "UPDATE jobs SET phase = $2, iteration = $3, total = $4, eta_secs = $6,
                             updated_ms = $7, losses = CASE WHEN $5::text = '{}' THEN losses ELSE $5 END
                         WHERE id = $1 AND state = 'running' AND lease_owner = $8",
                        &[&id, &phase, &iteration, &total, &losses, &eta_secs, &now, &me],
                    )
                    .await
                    .map_err(db)?;
                if n == 1 {
                    if let Some(data) = data {
                        append(&tx, &id, EventKind::Progress, data, now).await?;
                    }
                }
                tx.commit().await.map_err(db)?;
                Ok(n == 1)
            })
        })
    }

    fn event_if_running(&self, id: &str, kind: EventKind, data: Value) -> Result<bool, StoreError> {
        let (id, me) = (id.to_string(), self.replica.clone());
        self.call(move |c| {
            Box::pin(async move {
                let now = now_ms();
                let tx = c.transaction().await.map_err(db)?;
                let running = tx
                    .query_opt(
                        "SELECT 1 FROM jobs WHERE id = $1 AND state = 'running' AND lease_owner = $2 FOR UPDATE",
                        &[&id, &me],
                    )
                    .await
                    .map_err(db)?
                    .is_some();
                if running {
                    append(&tx, &id, kind, data, now).await?;
                }
                tx.commit().await.map_err(db)?;
                Ok(running)
            })
        })
    }

    fn events_after(
        &self,
        job_id: &str,
        after: i64,
        limit: u32,
    ) -> Result<Vec<EventRecord>, StoreError> {
        let job_id = job_id.to_string();
        self.call(move |c| {
            Box::pin(async move {
                let rows = c
                    .query(
                        "SELECT id, job_id, kind, data, created_ms FROM events
                         WHERE job_id = $1 AND id > $2 ORDER BY id LIMIT $3",
                        &[&job_id, &after, &(limit as i64)],
                    )
                    .await
                    .map_err(db)?;
                Ok(rows
                    .iter()
                    .map(|r| {
                        let kind: String = r.get(2);
                        let data: String = r.get(3);
                        event_record(r.get(0), r.get(1), &kind, &data, r.get(4))
                    })
                    .collect())
            })
        })
    }

    /// The database is the queue: nothing to put in a process's queue. Jobs this replica (by
    /// its id) was running when it stopped are made claimable at once instead of after their
    /// lease.
    fn recover(&self) -> Result<Vec<String>, StoreError> {
        let me = self.replica.clone();
        let n = self.call(move |c| {
            Box::pin(async move {
                c.execute(
                    "UPDATE jobs SET lease_until = now() WHERE state = 'running' AND lease_owner = $1",
                    &[&me],
                )
                .await
                .map_err(db)
            })
        })?;
        if n > 0 {
            tracing::info!(
                jobs = n,
                "jobs this replica ran before it stopped are claimable again"
            );
        }
        Ok(Vec::new())
    }

    fn expired(&self, before_ms: i64) -> Result<Vec<String>, StoreError> {
        self.call(move |c| {
            Box::pin(async move {
                let rows = c
                    .query(
                        "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'canceled')
                         AND finished_ms < $1 ORDER BY seq",
                        &[&before_ms],
                    )
                    .await
                    .map_err(db)?;
                Ok(rows.iter().map(|r| r.get(0)).collect())
            })
        })
    }

    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        let id = id.to_string();
        self.call(move |c| {
            Box::pin(async move {
                let tx = c.transaction().await.map_err(db)?;
                for table in ["events", "webhook_outbox", "job_webhooks"] {
                    tx.execute(&format!("DELETE FROM {table} WHERE job_id = $1"), &[&id])
                        .await
                        .map_err(db)?;
                }
                let n = tx
                    .execute("DELETE FROM jobs WHERE id = $1", &[&id])
                    .await
                    .map_err(db)?;
                tx.commit().await.map_err(db)?;
                Ok(n == 1)
            })
        })
    }

    fn subscribe(&self) -> watch::Receiver<i64> {
        self.last_event.subscribe()
    }

    fn check_writable(&self) -> Result<(), StoreError> {
        self.call(|c| {
            Box::pin(async move {
                c.execute("UPDATE jobs SET updated_ms = updated_ms WHERE false", &[])
                    .await
                    .map_err(db)?;
                Ok(())
            })
        })
    }

    fn set_query_only(&self, on: bool) -> Result<(), StoreError> {
        let mode = if on { "READ ONLY" } else { "READ WRITE" };
        self.call(move |c| {
            Box::pin(async move {
                c.batch_execute(&format!(
                    "SET SESSION CHARACTERISTICS AS TRANSACTION {mode}"
                ))
                .await
                .map_err(db)
            })
        })
    }
}

/// `LISTEN` on a connection of its own: event notifications wake event streams, job
/// notifications wake idle workers. Reconnects after a second when the connection is lost
/// (meanwhile `poll_events` and the workers' poll stand in).
async fn listen(
    url: String,
    events: Arc<watch::Sender<i64>>,
    bell: Arc<Bell>,
    stop: CancellationToken,
) {
    let mut warned = false;
    loop {
        match tokio_postgres::connect(&url, NoTls).await {
            Ok((client, mut conn)) => {
                let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
                let driver = tokio::spawn(async move {
                    let mut messages = futures::stream::poll_fn(move |cx| conn.poll_message(cx));
                    while let Some(m) = messages.next().await {
                        match m {
                            Ok(AsyncMessage::Notification(n)) => {
                                if tx.send(n).is_err() {
                                    return;
                                }
                            }
                            Ok(_) => {}
                            Err(e) => {
                                tracing::warn!("PostgreSQL notification connection lost: {e}");
                                return;
                            }
                        }
                    }
                });
                if client
                    .batch_execute("LISTEN mt_events; LISTEN mt_jobs")
                    .await
                    .is_ok()
                {
                    warned = false;
                    // Whatever was notified while no one listened: look again.
                    events.send_modify(|_| {});
                    bell.ring();
                    loop {
                        tokio::select! {
                            n = rx.recv() => match n {
                                Some(n) if n.channel() == "mt_events" => {
                                    let id = n.payload().parse::<i64>().unwrap_or(0);
                                    // Always wake: ids of different jobs may commit out of order.
                                    events.send_modify(|v| *v = (*v).max(id));
                                }
                                Some(_) => bell.ring(),
                                None => break,
                            },
                            _ = stop.cancelled() => {
                                driver.abort();
                                return;
                            }
                        }
                    }
                }
                driver.abort();
            }
            Err(e) => {
                if !warned {
                    tracing::warn!("cannot listen for PostgreSQL notifications: {e}; polling");
                    warned = true;
                }
            }
        }
        tokio::select! {
            _ = tokio::time::sleep(POLL) => {}
            _ = stop.cancelled() => return,
        }
    }
}

/// The fallback for lost notifications: wake event streams when the newest event id changed.
async fn poll_events(conn: Arc<Conn>, events: Arc<watch::Sender<i64>>, stop: CancellationToken) {
    let mut seen = *events.borrow();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(POLL) => {}
            _ = stop.cancelled() => return,
        }
        let max = conn
            .with(|c| {
                Box::pin(async move {
                    let row = c
                        .query_one("SELECT COALESCE(MAX(id), 0) FROM events", &[])
                        .await
                        .map_err(db)?;
                    Ok(row.get::<_, i64>(0))
                })
            })
            .await;
        if let Ok(max) = max {
            if max != seen {
                seen = max;
                events.send_modify(|v| *v = (*v).max(max));
            }
        }
    }
}
