//! The shared queue's side of the PostgreSQL store: a replica claims the oldest queued job (or a
//! running one whose lease expired) with `FOR UPDATE SKIP LOCKED`, renews its leases, and counts
//! the queue.

use std::sync::{Condvar, Mutex};
use std::time::Duration;

use super::{append, db, parse_state, PgStore};
use crate::error_code::ErrorCode;
use crate::job::Phase;
use crate::service::state::JobState;
use crate::service::store::{
    end_event, now_ms, state_event, EventKind, JobError, JobRecord, JobStore, StoreError,
};

/// A job whose replicas keep dying while they run it (a crash in the engine, memory
/// exhaustion) fails after this many takeovers instead of taking replica after replica down.
pub const MAX_TAKEOVERS: i32 = 3;

/// Wakes workers waiting for a job (a job was queued, or a replica gave one back).
#[derive(Default)]
pub(crate) struct Bell {
    rung: Mutex<u64>,
    cv: Condvar,
}

impl Bell {
    pub fn ring(&self) {
        *self.rung.lock().unwrap_or_else(|p| p.into_inner()) += 1;
        self.cv.notify_all();
    }

    /// The current count, to wait past.
    pub fn count(&self) -> u64 {
        *self.rung.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Wait until rung after `seen`, or `timeout`.
    pub fn wait(&self, seen: u64, timeout: Duration) {
        let g = self.rung.lock().unwrap_or_else(|p| p.into_inner());
        let _ = self
            .cv
            .wait_timeout_while(g, timeout, |n| *n == seen)
            .map_err(|p| p.into_inner());
    }
}

enum Claimed {
    Nothing,
    /// A job taken over too often, failed instead.
    GaveUp(String),
    Job(String, Option<String>),
}

/// A job this replica just claimed, now `running` under its lease.
pub struct Claim {
    pub job: JobRecord,
    /// The replica whose lease expired, when the job was taken over from it.
    pub taken_from: Option<String>,
}

impl PgStore {
    /// Claim the oldest queued job, or a running one whose lease expired, for this replica.
    pub fn claim(&self) -> Result<Option<Claim>, StoreError> {
        loop {
            match self.claim_once()? {
                Claimed::Nothing => return Ok(None),
                Claimed::GaveUp(id) => {
                    tracing::warn!(job = %id, "job failed: its replicas stopped {MAX_TAKEOVERS} times while running it");
                }
                Claimed::Job(id, taken_from) => {
                    let job = self.get(&id)?.ok_or(StoreError::NotFound(id))?;
                    return Ok(Some(Claim { job, taken_from }));
                }
            }
        }
    }

    fn claim_once(&self) -> Result<Claimed, StoreError> {
        let (me, lease) = (self.replica.clone(), self.lease_ms());
        self.call(move |c| {
            Box::pin(async move {
                let tx = c.transaction().await.map_err(db)?;
                let Some(row) = tx
                    .query_opt(
                        "SELECT id, state, phase, lease_owner, takeovers FROM jobs
                         WHERE state = 'queued' OR (state = 'running' AND lease_until < now())
                         ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED",
                        &[],
                    )
                    .await
                    .map_err(db)?
                else {
                    return Ok(Claimed::Nothing);
                };
                let id: String = row.get(0);
                let state: String = row.get(1);
                let phase: String = row.get(2);
                let from = parse_state(&state)?;
                let taken_from = match from {
                    // A takeover is no state change: the job stays running, under a new lease.
                    JobState::Running => Some(row.get::<_, Option<String>>(3).unwrap_or_default()),
                    _ => {
                        from.transition(JobState::Running)?;
                        None
                    }
                };
                let now = now_ms();
                let takeovers: i32 = row.get(4);
                if taken_from.is_some() && takeovers >= MAX_TAKEOVERS {
                    let error = JobError::new(
                        ErrorCode::InternalError,
                        &format!(
                            "the replicas running this job stopped {} times without finishing it (the last one: `{}`); it is not tried again",
                            takeovers + 1,
                            taken_from.as_deref().unwrap_or("")
                        ),
                    );
                    JobState::Running.transition(JobState::Failed)?;
                    tx.execute(
                        "UPDATE jobs SET state = 'failed', updated_ms = $2, finished_ms = $2,
                             eta_secs = NULL, error_code = $3, error_message = $4,
                             lease_owner = NULL, lease_until = NULL
                         WHERE id = $1",
                        &[&id, &now, &error.code, &error.message],
                    )
                    .await
                    .map_err(db)?;
                    let phase = Phase::parse(&phase).unwrap_or(Phase::Queued);
                    let data = state_event(JobState::Failed, phase, Some(&error.message));
                    append(&tx, &id, EventKind::State, data, now).await?;
                    let end = end_event(JobState::Failed, Some(&error));
                    append(&tx, &id, EventKind::End, end, now).await?;
                    tx.commit().await.map_err(db)?;
                    return Ok(Claimed::GaveUp(id));
                }
                tx.execute(
                    "UPDATE jobs SET state = 'running', updated_ms = $2, started_ms = $2,
                         attempts = attempts + 1, replica = $3, lease_owner = $3,
                         lease_until = now() + $4::float8 * interval '1 millisecond',
                         takeovers = takeovers + CASE WHEN $5 THEN 1 ELSE 0 END
                     WHERE id = $1",
                    &[&id, &now, &me, &lease, &taken_from.is_some()],
                )
                .await
                .map_err(db)?;
                let phase = Phase::parse(&phase).unwrap_or(Phase::Queued);
                let reason = taken_from.as_ref().map(|old| {
                    format!(
                        "replica `{old}` stopped renewing its lease; replica `{me}` took the job over and resumes it from its checkpoint"
                    )
                });
                let data = state_event(JobState::Running, phase, reason.as_deref());
                append(&tx, &id, EventKind::State, data, now).await?;
                tx.commit().await.map_err(db)?;
                Ok(Claimed::Job(id, taken_from))
            })
        })
    }

    /// Extend this replica's leases on `ids`; returns those it no longer holds (canceled, or
    /// taken over after its lease expired).
    pub fn renew(&self, ids: Vec<String>) -> Result<Vec<String>, StoreError> {
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let (me, lease) = (self.replica.clone(), self.lease_ms());
        let held: Vec<String> = self.call(move |c| {
            Box::pin(async move {
                let rows = c
                    .query(
                        "UPDATE jobs SET lease_until = now() + $3::float8 * interval '1 millisecond'
                         WHERE id = ANY($1) AND state = 'running' AND lease_owner = $2
                         RETURNING id",
                        &[&ids, &me, &lease],
                    )
                    .await
                    .map_err(db)?;
                let held: Vec<String> = rows.iter().map(|r| r.get(0)).collect();
                Ok(ids.into_iter().filter(|i| !held.contains(i)).collect())
            })
        })?;
        Ok(held)
    }

    /// Jobs waiting for any replica.
    pub fn queued(&self) -> Result<usize, StoreError> {
        self.call(|c| {
            Box::pin(async move {
                let row = c
                    .query_one("SELECT count(*) FROM jobs WHERE state = 'queued'", &[])
                    .await
                    .map_err(db)?;
                Ok(row.get::<_, i64>(0) as usize)
            })
        })
    }

    /// Place (0 = next) of a queued job among all queued jobs.
    pub fn position(&self, id: &str) -> Result<Option<usize>, StoreError> {
        let id = id.to_string();
        self.call(move |c| {
            Box::pin(async move {
                let row = c
                    .query_opt(
                        "SELECT (SELECT count(*) FROM jobs q WHERE q.state = 'queued' AND q.seq < j.seq)
                         FROM jobs j WHERE j.id = $1 AND j.state = 'queued'",
                        &[&id],
                    )
                    .await
                    .map_err(db)?;
                Ok(row.map(|r| r.get::<_, i64>(0) as usize))
            })
        })
    }
}
