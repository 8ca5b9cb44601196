//! One optimisation step of a stage, the same for a job and for the benchmark: a `Step` holds
//! the stage's constant inputs, builds every graph input of an iteration, runs the stage's graph
//! and applies the gradient.

mod pixel;
mod projection;
mod transfer;

pub use pixel::{PixelStep, PixelTargets, PixelVarying};
pub use projection::ProjectionStep;
pub use transfer::TransferStep;

use super::adam::Adam;
use super::variables::Variables;
use crate::job::spec::Weights;
use crate::job::Phase;
use crate::runtime::{GraphSession, Input, Outputs};

/// The stages of a job, numbered as their random streams and checkpoints know them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// The generator's latent fitted to the input maps.
    Projection = 1,
    /// The look of the photos, on the latent or on the maps.
    Transfer = 2,
    /// Per pixel at the refinement resolution.
    Refine = 3,
}

impl Stage {
    /// The number in random streams and checkpoints.
    pub fn id(self) -> u64 {
        self as u64
    }

    /// The name in summaries, previews and logs.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Projection => "projection",
            Stage::Transfer => "transfer",
            Stage::Refine => "refine",
        }
    }

    pub fn phase(self) -> Phase {
        match self {
            Stage::Projection => Phase::Projection,
            Stage::Transfer => Phase::Transfer,
            Stage::Refine => Phase::Refine,
        }
    }
}

/// One iteration of a stage: `varying(it)` draws or schedules what changes from one iteration
/// to the next, `inputs` adds the constant inputs, `run` runs the graph, `update` moves the
/// variables along the gradient.
pub trait Step {
    /// What changes between iterations (style directions and samples, a view's origin, a weight
    /// schedule); a function of the iteration alone, so a resumed job draws the same.
    type Varying: Send;

    /// The graph the step runs.
    fn graph(&self) -> &str;

    fn varying(&self, iteration: u32) -> Self::Varying;

    /// Every input of the graph, by name.
    fn inputs<'a>(
        &'a self,
        vars: &'a Variables,
        varying: &'a Self::Varying,
    ) -> anyhow::Result<Vec<(&'a str, Input<'a>)>>;

    /// Puts the variables back into their valid range after an update.
    fn project(&self, _vars: &mut [f32]) {}

    fn run(
        &self,
        session: &mut GraphSession,
        vars: &Variables,
        varying: &Self::Varying,
    ) -> anyhow::Result<Outputs> {
        session.run(&self.inputs(vars, varying)?)
    }

    /// The Adam update from the graph's `grad_<variable>` outputs, then `project`.
    fn update(
        &self,
        vars: &mut Variables,
        adam: &mut Adam,
        outputs: &mut Outputs,
    ) -> anyhow::Result<()> {
        let grad = vars.gradient(outputs)?;
        adam.update(&mut vars.data, &grad);
        self.project(&mut vars.data);
        Ok(())
    }
}

/// The loss weights every transfer and per-pixel graph takes.
#[derive(Debug, Clone)]
pub struct StyleWeights {
    style: [f32; 1],
    content: [f32; 1],
    layers: Vec<f32>,
}

impl StyleWeights {
    pub fn from_spec(w: &Weights) -> StyleWeights {
        StyleWeights {
            style: [w.style],
            content: [w.content],
            layers: w.style_layers.clone(),
        }
    }

    fn inputs(&self) -> anyhow::Result<[(&'static str, Input<'_>); 3]> {
        Ok([
            ("style_weight", Input::f32(&self.style, &[1])?),
            ("content_weight", Input::f32(&self.content, &[1])?),
            (
                "style_layer_weights",
                Input::f32(&self.layers, &[self.layers.len()])?,
            ),
        ])
    }
}
