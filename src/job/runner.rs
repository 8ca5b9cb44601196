//! The interface between the job system and the engine: what a runner gets, how it reports, what it returns.

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::progress::Progress;
use super::spec::ResolvedSpec;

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
    /// `map`, `render`, `preview` or `report`.
    pub kind: String,
}

pub enum RunOutcome {
    Completed {
        files: Vec<ResultFile>,
        summary: serde_json::Value,
    },
    Canceled,
}

/// One job's optimisation. A worker thread owns its runner for its whole life (sessions are
/// expensive to build and `Session::run` needs `&mut`), so `run` takes `&mut self`.
pub trait JobRunner {
    fn run(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> anyhow::Result<RunOutcome>;
}

/// Builds a runner; called once by each worker thread, on that thread.
pub type RunnerFactory = Arc<dyn Fn() -> anyhow::Result<Box<dyn JobRunner>> + Send + Sync>;
