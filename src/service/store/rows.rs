//! Rows as both databases hold them, and how they become the records of `store`.

use anyhow::Context;
use serde_json::{json, Value};

use super::{rfc3339, EventKind, EventRecord, JobError, JobRecord};
use crate::job::Phase;
use crate::service::state::JobState;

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
