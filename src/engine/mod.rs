//! One job's optimisation inside ONNX Runtime: projection, transfer, per-pixel refinement,
//! Adam, sampling from the job seed, checkpoints and outputs.

pub mod adam;
pub mod bench;
pub mod checkpoint;
pub mod inputs;
pub mod job;
pub mod outputs;
pub mod sampling;
pub mod style;
pub mod variables;

use std::sync::Arc;

pub use job::EngineRunner;

use crate::job::{JobRunner, RunnerFactory};
use crate::material::DecodeLimits;
use crate::runtime::{Bundle, SessionTuning};

/// What each worker thread calls once to get its own runner (its own ORT sessions).
/// `limits` are the decode limits the API validated uploads with, so a job it accepted decodes.
pub fn runner_factory(
    bundle: Arc<Bundle>,
    tuning: SessionTuning,
    limits: DecodeLimits,
) -> anyhow::Result<RunnerFactory> {
    crate::runtime::ort_env::init()?;
    Ok(Arc::new(move || {
        let mut runner = EngineRunner::new(bundle.clone(), tuning.clone())?;
        runner.limits = limits;
        Ok(Box::new(runner) as Box<dyn JobRunner>)
    }))
}
