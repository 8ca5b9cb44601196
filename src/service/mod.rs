//! The job system: life cycle, intake, persistence (embedded SQLite or shared PostgreSQL), job
//! files, queue, worker threads, cancellation, leases and recovery.

pub mod backend;
pub mod bridge;
pub mod files;
pub mod intake;
pub mod job_service;
pub mod layout;
pub mod local;
pub mod metrics;
pub mod queue;
mod shared;
pub mod state;
pub mod storage_health;
pub mod store;
pub mod submission;
pub mod webhook;
pub mod worker;

pub use backend::{Backend, ClusterConfig};
pub use job_service::{JobService, ServiceConfig, ServiceError, Submitted};
pub use metrics::{Gauges, Metrics};
pub use shared::WorkerStatus;
pub use state::JobState;
pub use store::{EventKind, Idempotency, JobRecord, JobStore};

/// The span of every log line about one job: its id is on each of them (`job{id=...}` in text
/// logs, `span.id` in JSON logs).
pub fn job_span(id: &str) -> tracing::Span {
    tracing::info_span!("job", id = %id)
}
