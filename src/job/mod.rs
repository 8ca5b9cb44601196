//! One job as the engine sees it: the resolved spec it runs, the phases and progress it reports,
//! and the runner interface between the job system and the engine.

pub mod progress;
pub mod resolution;
pub mod runner;
pub mod spec;

pub use progress::{Phase, Progress};
pub use runner::{
    Fault, JobContext, JobControl, JobRunner, ResultFile, RunError, RunOutcome, RunnerFactory,
};
pub use spec::{Defaults, ResolvedSpec};
