//! The job system: life cycle, intake, persistence, queue, worker threads, cancellation and recovery.

pub mod intake;
pub mod layout;
pub mod local;
pub mod queue;
pub mod service;
pub mod state;
pub mod storage;
pub mod store;
pub mod worker;

pub use service::{JobService, ServiceConfig, ServiceError};
pub use state::JobState;
pub use store::{EventKind, JobRecord};
pub use worker::WorkerStatus;
