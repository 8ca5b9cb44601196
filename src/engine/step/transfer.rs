//! The transfer step on the latent: the generator's maps towards the photos' style while their
//! content stays that of the input maps.

use ndarray::ArrayD;

use super::{Stage, Step, StyleWeights};
use crate::engine::light::LightInputs;
use crate::engine::style::{StyleProblem, StyleStep};
use crate::engine::variables::Variables;
use crate::job::{Fault, ResolvedSpec, RunError};
use crate::runtime::{Bundle, Input};

pub struct TransferStep {
    graph: String,
    /// `content_features` of the input maps.
    content: ArrayD<f32>,
    pub style: StyleProblem,
    light: LightInputs,
    weights: StyleWeights,
    seed: u64,
}

impl TransferStep {
    /// Runs the bundle's transfer graph for the spec's loss that takes the style's rules.
    pub fn new(
        bundle: &Bundle,
        spec: &ResolvedSpec,
        content: ArrayD<f32>,
        style: StyleProblem,
    ) -> Result<TransferStep, RunError> {
        // A spec that asks for more rules than the bundle's graphs take, or another loss.
        let graph = bundle
            .rule_variant(
                "transfer",
                bundle.info.resolution,
                spec.loss.as_str(),
                style.rules.len(),
            )
            .input_fault()?;
        let style = style.for_graph(bundle, &graph, spec.loss)?;
        Ok(TransferStep {
            graph,
            content,
            style,
            light: LightInputs::from_spec(&spec.light),
            weights: StyleWeights::from_spec(&spec.weights),
            seed: spec.seed,
        })
    }
}

impl Step for TransferStep {
    type Varying = StyleStep;

    fn graph(&self) -> &str {
        &self.graph
    }

    fn varying(&self, it: u32) -> StyleStep {
        self.style.step(self.seed, Stage::Transfer.id(), it as u64)
    }

    fn inputs<'a>(
        &'a self,
        vars: &'a Variables,
        style: &'a StyleStep,
    ) -> anyhow::Result<Vec<(&'a str, Input<'a>)>> {
        let mut inputs = vars.inputs()?;
        inputs.extend(self.light.inputs());
        inputs.push(("content_target", Input::F32(self.content.view())));
        inputs.extend(style.inputs()?);
        inputs.extend(self.weights.inputs()?);
        Ok(inputs)
    }
}
