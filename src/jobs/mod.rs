//! Jobs: life cycle, spec, persistence, queue, worker threads, cancellation and recovery.

pub mod intake;
pub mod layout;
pub mod local;
pub mod queue;
pub mod runner;
pub mod service;
pub mod spec;
pub mod state;
pub mod storage;
pub mod store;
pub mod worker;

pub use runner::{
    JobContext, JobControl, JobRunner, Progress, ResultFile, RunOutcome, RunnerFactory,
};
pub use service::{JobService, ServiceConfig, ServiceError};
pub use spec::{Defaults, ResolvedSpec};
pub use state::{JobState, Phase};
pub use store::{EventKind, JobRecord};
pub use worker::WorkerStatus;
