//! The optimisation loop every stage runs: a step per iteration, Adam, the best iterate kept,
//! progress, previews, checkpoints, cancellation and resume.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::anyhow;

use super::adam::Adam;
use super::checkpoint::StageState;
use super::job_run::JobRun;
use super::step::{Stage, Step};
use super::variables::Variables;
use crate::job::{Fault, Progress, RunError};
use crate::material;
use crate::runtime::{GraphSession, Outputs};

/// Write a checkpoint every this many iterations (and when stopping).
const CHECKPOINT_EVERY: u32 = 10;

/// One stage to optimise: which, for how many iterations, how fast.
pub struct StagePlan {
    pub stage: Stage,
    pub iterations: u32,
    pub lr: f32,
    pub betas: [f32; 2],
    /// Stop once the loss is below this.
    pub early_stop: Option<f32>,
}

/// What a stage ends with.
pub struct StageResult {
    /// The iterate with the lowest loss (the last one when canceled).
    pub best: Variables,
    pub summary: serde_json::Value,
    pub canceled: bool,
}

/// The scalar outputs of a step (the loss and its terms) by name.
pub fn scalar_terms(out: &Outputs) -> BTreeMap<String, f32> {
    out.0
        .iter()
        .filter(|(k, a)| !k.starts_with("grad_") && a.ndim() == 0)
        .map(|(k, a)| (k.clone(), a.iter().next().copied().unwrap_or(f32::NAN)))
        .collect()
}

impl JobRun<'_> {
    /// Run `step` from `start` for the stage `plan` describes, on the session of its graph.
    pub(super) fn optimise<S: Step>(
        &mut self,
        plan: &StagePlan,
        step: &S,
        start: Variables,
    ) -> Result<StageResult, RunError> {
        let mut session = self.graphs.checkout(step.graph())?;
        let result = self.iterate(plan, step, &mut session, start);
        self.graphs.checkin(session);
        result
    }

    fn iterate<S: Step>(
        &mut self,
        plan: &StagePlan,
        step: &S,
        session: &mut GraphSession,
        start: Variables,
    ) -> Result<StageResult, RunError> {
        let (name, stage) = (plan.stage.name(), plan.stage.id());
        let mut st = StageState {
            adam: Adam::for_variables(&start, plan.lr, plan.betas),
            best: start.data.clone(),
            vars: start,
            best_loss: f32::INFINITY,
            first: BTreeMap::new(),
        };
        let mut it0 = 0;
        if let Some(r) = self.resume.take_if(|r| r.stage == stage) {
            it0 = r.restore(&mut st)?;
            tracing::info!(job = %self.ctx.id, stage = name, iteration = it0, "resuming from checkpoint");
        }
        let checkpoint = &self.ctx.checkpoint_path;
        let mut last: BTreeMap<String, f32> = BTreeMap::new();
        let t0 = Instant::now();
        let mut it = it0;
        let mut stopped_early = false;
        while it < plan.iterations {
            if self.ctl.is_canceled() {
                st.save(checkpoint, stage, it, &self.summaries)
                    .storage_fault()?;
                return Ok(StageResult {
                    best: st.vars,
                    summary: serde_json::Value::Null,
                    canceled: true,
                });
            }
            let varying = step.varying(it);
            let mut out = step.run(session, &st.vars, &varying)?;
            let loss = out.scalar("loss")?;
            last = scalar_terms(&out);
            if st.first.is_empty() {
                st.first = last.clone();
            }
            if loss.is_finite() && loss < st.best_loss {
                st.best_loss = loss;
                st.best.copy_from_slice(&st.vars.data);
            }
            step.update(&mut st.vars, &mut st.adam, &mut out)?;
            it += 1;
            self.ctl.progress(&Progress {
                phase: plan.stage.phase(),
                iteration: it,
                total: plan.iterations,
                losses: last.clone(),
            });
            let every = self.ctx.spec.preview_every;
            if every > 0 && (it % every == 0 || it == plan.iterations) {
                self.preview(name, it, &st.vars)?;
            }
            if it % CHECKPOINT_EVERY == 0 && it < plan.iterations {
                st.save(checkpoint, stage, it, &self.summaries)
                    .storage_fault()?;
            }
            if plan.early_stop.is_some_and(|e| loss < e) {
                stopped_early = true;
                break;
            }
        }
        if !st.best_loss.is_finite() {
            if plan.iterations > 0 {
                return Err(anyhow!("{name}: the loss was never finite").into());
            }
            st.best.copy_from_slice(&st.vars.data);
        }
        let mut best = st.vars;
        best.data = st.best;
        let secs = t0.elapsed().as_secs_f64();
        let done = it - it0;
        let summary = serde_json::json!({
            "iterations": it,
            "iterations_this_run": done,
            "seconds_this_run": secs,
            "seconds_per_iteration": if done > 0 { secs / done as f64 } else { 0.0 },
            "stopped_early": stopped_early,
            "first_losses": st.first,
            "last_losses": last,
            "best_loss": st.best_loss,
        });
        // The next stage starts from here; a checkpoint at its iteration 0 follows.
        self.summaries.insert(name.to_string(), summary.clone());
        Ok(StageResult {
            best,
            summary,
            canceled: false,
        })
    }

    /// A rendering of the current iterate under the job's light, in `previews/`.
    fn preview(&mut self, name: &str, it: u32, vars: &Variables) -> Result<(), RunError> {
        let maps = if vars.is_maps() {
            vars.to_maps()?
        } else {
            self.graphs.generate(vars)?
        };
        let img = self.graphs.render(&maps, &self.prepared.light)?;
        let file = format!("previews/{name}_{it:04}.png");
        let path = self.ctx.output_dir.join(&file);
        let tmp = path.with_extension("tmp");
        let png = material::try_encode_rgb_png8(&img).map_err(anyhow::Error::from)?;
        std::fs::write(&tmp, png)?;
        std::fs::rename(&tmp, &path)?;
        self.ctl.preview_ready(&file);
        Ok(())
    }
}
