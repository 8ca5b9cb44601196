//! The job system: life cycle, intake, persistence, queue, worker threads, cancellation and recovery.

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
pub use service::{JobService, ServiceConfig, ServiceError, Submitted};
pub use state::JobState;
pub use store::{EventKind, Idempotency, JobRecord};
pub use worker::WorkerStatus;
