//! The JSON shapes clients see for jobs, job lists and results (`proto/openapi.yaml` describes the same).

use std::collections::BTreeMap;

use serde::Serialize;

use crate::job::{Phase, ResolvedSpec};
use crate::service::store::{now_ms, rfc3339, JobError, JobRecord};
use crate::service::JobState;

#[derive(Debug, Clone, Serialize)]
pub struct JobResource {
    pub id: String,
    pub state: JobState,
    pub phase: Phase,
    pub progress: ProgressView,
    /// Latest loss terms reported by the engine.
    pub losses: BTreeMap<String, f32>,
    /// Estimated seconds until the job is done (running jobs only).
    pub eta_seconds: Option<f64>,
    /// Jobs ahead of this one in the queue (queued jobs only).
    pub queue_position: Option<usize>,
    pub attempts: u32,
    /// The replica that runs or ran the latest attempt (null with the embedded store).
    pub replica: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
    pub error: Option<JobError>,
    /// How the result compares with its photos and input (`report.json`'s `quality`), once the
    /// job succeeded: texture distances, structure kept, seams.
    pub quality: Option<serde_json::Value>,
    pub spec: ResolvedSpec,
    pub links: JobLinks,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProgressView {
    /// Iterations done in the current phase.
    pub iteration: u32,
    /// Iterations of the current phase.
    pub total: u32,
    /// iteration / total of the current phase, 0..1.
    pub fraction: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct JobLinks {
    #[serde(rename = "self")]
    pub self_: String,
    pub events: String,
    /// Absent once the job is finished.
    pub cancel: Option<String>,
    /// Present once the job succeeded.
    pub result: Option<String>,
    pub result_zip: Option<String>,
}

impl JobResource {
    pub fn new(rec: &JobRecord, queue_position: Option<usize>) -> JobResource {
        let base = format!("/jobs/{}", rec.id);
        let succeeded = rec.state == JobState::Succeeded;
        // The stored ETA was computed at the last progress write; count down from there.
        let eta_seconds = match (rec.state, rec.eta_secs) {
            (JobState::Running, Some(eta)) => {
                let since = (now_ms() - rec.updated_ms).max(0) as f64 / 1000.0;
                Some(((eta - since).max(0.0) * 10.0).round() / 10.0)
            }
            _ => None,
        };
        JobResource {
            id: rec.id.clone(),
            state: rec.state,
            phase: rec.phase,
            progress: ProgressView {
                iteration: rec.iteration,
                total: rec.total,
                fraction: if rec.total > 0 {
                    (rec.iteration as f64 / rec.total as f64).min(1.0)
                } else {
                    0.0
                },
            },
            losses: rec.losses.clone(),
            eta_seconds,
            queue_position: if rec.state == JobState::Queued {
                queue_position
            } else {
                None
            },
            attempts: rec.attempts,
            replica: rec.replica.clone(),
            created_at: rfc3339(rec.created_ms),
            started_at: rec.started_ms.map(rfc3339),
            finished_at: rec.finished_ms.map(rfc3339),
            updated_at: rfc3339(rec.updated_ms),
            error: rec.error.clone(),
            quality: rec
                .summary
                .as_ref()
                .and_then(|s| s.get("quality"))
                .filter(|_| succeeded)
                .cloned(),
            spec: rec.spec.clone(),
            links: JobLinks {
                self_: base.clone(),
                events: format!("{base}/events"),
                cancel: (!rec.state.is_terminal()).then(|| format!("{base}/cancel")),
                result: succeeded.then(|| format!("{base}/result")),
                result_zip: succeeded.then(|| format!("{base}/result.zip")),
            },
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct JobList {
    pub jobs: Vec<JobResource>,
    /// Pass as `cursor` to get the next (older) page; null on the last page.
    pub next_cursor: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ResultResource {
    pub job_id: String,
    pub files: Vec<ResultFileView>,
    pub zip: String,
    /// What the engine reports about the run (losses before/after, timings, ...).
    pub summary: Option<serde_json::Value>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ResultFileView {
    pub name: String,
    pub media_type: String,
    pub kind: String,
    pub url: String,
    pub bytes: Option<u64>,
}
