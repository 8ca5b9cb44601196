//! The job system: life cycle, intake, persistence (embedded SQLite or shared PostgreSQL), job
//! files, queue, worker threads, cancellation, leases and recovery.

pub mod bridge;
pub mod files;
pub mod intake;
pub mod layout;
pub mod local;
pub mod metrics;
pub mod queue;
pub mod service;
pub mod state;
pub mod storage;
pub mod store;
pub mod webhook;
pub mod worker;

pub use metrics::{Gauges, Metrics};
pub use service::{ClusterConfig, JobService, ServiceConfig, ServiceError, Submitted};
pub use state::JobState;
pub use store::{EventKind, Idempotency, JobRecord, JobStore};
pub use worker::WorkerStatus;
