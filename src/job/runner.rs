//! The interface between the job system and the engine: what a runner gets, how it reports, what it returns.

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::progress::Progress;
use super::spec::ResolvedSpec;
use crate::error_code::ErrorCode;

/// Everything one run of a job needs. Inputs are the raw uploaded bytes, stored without an
/// extension under their canonical names (`albedo`, `normal`, `roughness`, `specular`, `target0`,
/// `target1`, ..., `material_mask`, `target_mask0`, ...); the runner decodes them itself.
#[derive(Debug, Clone)]
pub struct JobContext {
    pub id: String,
    pub spec: ResolvedSpec,
    pub input_dir: PathBuf,
    pub output_dir: PathBuf,
    /// Resume from here when it exists; the runner writes it (atomically) itself.
    pub checkpoint_path: PathBuf,
}

/// The runner's line back to the job system while it works.
pub trait JobControl: Sync {
    /// True once the job was canceled or the server is shutting down: stop at the next
    /// iteration and return `RunOutcome::Canceled` (after writing a checkpoint, ideally).
    fn is_canceled(&self) -> bool;
    /// Called as often as the runner likes (every iteration is fine); the job system throttles.
    fn progress(&self, p: &Progress);
    /// A preview file (relative to `output_dir`) has been written completely.
    fn preview_ready(&self, file: &str);
}

/// One output file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResultFile {
    /// Relative to `output_dir`, e.g. `albedo.png`, `previews/transfer_0050.png`.
    pub name: String,
    pub media_type: String,
    /// `map`, `render`, `animation`, `frame`, `preview` or `report`.
    pub kind: String,
}

pub enum RunOutcome {
    Completed {
        files: Vec<ResultFile>,
        summary: serde_json::Value,
    },
    Canceled,
}

/// Why a run failed, by whose fault: each kind is one job failure code. The message is the
/// whole error chain.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The inputs or the spec do not fit in a way only the run can see: a rule's mask that is
    /// not there, a spec resolved against another bundle (after a restart on a new one).
    #[error("{0:#}")]
    Input(anyhow::Error),
    /// ONNX Runtime or a graph failed, or the optimisation went wrong (a loss never finite).
    #[error("{0:#}")]
    Engine(anyhow::Error),
    /// The job's files could not be read or written (inputs, checkpoints, previews, outputs).
    #[error("{0:#}")]
    Storage(anyhow::Error),
}

impl RunError {
    /// The code the job fails with.
    pub fn code(&self) -> ErrorCode {
        match self {
            RunError::Input(_) | RunError::Engine(_) => ErrorCode::EngineError,
            RunError::Storage(_) => ErrorCode::StorageError,
        }
    }

    /// Whose fault, for the logs.
    pub fn kind(&self) -> &'static str {
        match self {
            RunError::Input(_) => "input",
            RunError::Engine(_) => "engine",
            RunError::Storage(_) => "storage",
        }
    }
}

/// An error no call site classified is the engine's.
impl From<anyhow::Error> for RunError {
    fn from(e: anyhow::Error) -> RunError {
        RunError::Engine(e)
    }
}

/// A file operation's failure is a storage fault.
impl From<std::io::Error> for RunError {
    fn from(e: std::io::Error) -> RunError {
        RunError::Storage(e.into())
    }
}

/// Classifies the error of a result at the place that knows whose fault it is.
pub trait Fault<T> {
    fn input_fault(self) -> Result<T, RunError>;
    fn storage_fault(self) -> Result<T, RunError>;
}

impl<T, E: Into<anyhow::Error>> Fault<T> for Result<T, E> {
    fn input_fault(self) -> Result<T, RunError> {
        self.map_err(|e| RunError::Input(e.into()))
    }

    fn storage_fault(self) -> Result<T, RunError> {
        self.map_err(|e| RunError::Storage(e.into()))
    }
}

/// One job's optimisation. A worker thread owns its runner for its whole life (sessions are
/// expensive to build and `Session::run` needs `&mut`), so `run` takes `&mut self`.
pub trait JobRunner {
    fn run(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> Result<RunOutcome, RunError>;
}

/// Builds a runner; called once by each worker thread, on that thread.
pub type RunnerFactory = Arc<dyn Fn() -> anyhow::Result<Box<dyn JobRunner>> + Send + Sync>;
