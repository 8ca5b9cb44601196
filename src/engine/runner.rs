//! The engine behind `JobRunner`: a worker's graphs and decode limits, and the factory each
//! worker thread calls once to build its own.

use std::sync::Arc;

use super::graphs::Graphs;
use super::job_run::JobRun;
use crate::job::{JobContext, JobControl, JobRunner, RunError, RunOutcome, RunnerFactory};
use crate::material::DecodeLimits;
use crate::runtime::{Bundle, SessionTuning};

/// Owns its ORT sessions (opened on first use) for the life of its worker thread.
pub struct EngineRunner {
    graphs: Graphs,
    pub limits: DecodeLimits,
}

impl EngineRunner {
    pub fn new(bundle: Arc<Bundle>, tuning: SessionTuning) -> anyhow::Result<EngineRunner> {
        let mut graphs = Graphs::new(bundle, tuning);
        // Open the generator now: a worker whose runtime does not work says so before any job.
        let g = graphs.checkout("generator")?;
        graphs.checkin(g);
        Ok(EngineRunner {
            graphs,
            limits: DecodeLimits::default(),
        })
    }
}

impl JobRunner for EngineRunner {
    fn run(&mut self, ctx: &JobContext, ctl: &dyn JobControl) -> Result<RunOutcome, RunError> {
        JobRun::new(&mut self.graphs, &self.limits, ctx, ctl)?.run()
    }
}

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
