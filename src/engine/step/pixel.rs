//! The per-pixel step: the maps themselves towards the photos' style, held to the reference
//! maps, at the generator resolution (the `pixel` prior) or at the refinement resolution.

use ndarray::{Array4, ArrayD};

use super::{Stage, Step, StyleWeights};
use crate::engine::graphs::view4;
use crate::engine::light::LightInputs;
use crate::engine::style::{StyleProblem, StyleStep, WrapShift};
use crate::engine::variables::Variables;
use crate::job::{Fault, ResolvedSpec, RunError};
use crate::material;
use crate::runtime::{Bundle, Input};

pub struct PixelStep {
    graph: String,
    stage: Stage,
    /// The maps the result is held to (L1), and whose content it keeps.
    reference: Array4<f32>,
    /// `content_features_circular` of the reference.
    content: ArrayD<f32>,
    pub style: StyleProblem,
    light: LightInputs,
    weights: StyleWeights,
    reference_weight: [f32; 1],
    smooth_weight: [f32; 1],
    seed: u64,
    resolution: usize,
    shift_multiple: usize,
    /// The specular channels of the start, kept as they are.
    specular: Vec<f32>,
    /// No normal leans further than this (`material::limit_tilt`).
    max_tilt: f32,
    /// The reference albedo's chroma, and the radius in pixels over which the change from it is
    /// averaged (`material::chroma`; 0 = per pixel). The reference, not the start: a resumed
    /// stage starts from its checkpoint and must keep to the same constraint.
    reference_chroma: Vec<f32>,
    chroma_radius: usize,
    chroma_allowed: f32,
}

/// A per-pixel iteration's style inputs and the origin of the wrapped view they are drawn in.
pub struct PixelVarying {
    pub style: StyleStep,
    pub shift: [i64; 2],
}

/// The constant inputs of a per-pixel stage.
pub struct PixelTargets {
    pub reference: Array4<f32>,
    pub content: ArrayD<f32>,
    pub style: StyleProblem,
    /// How much the photos' colour varies below the chroma box (`material::chroma::fine_spread`):
    /// as much as the albedo's chroma may change there.
    pub chroma_allowed: f32,
}

impl PixelStep {
    /// `stage` is `Transfer` (the `pixel` graphs) or `Refine` (the `refine` graphs at the
    /// resolution of `start`); `start` is where the maps start, whose specular channels stay.
    pub fn new(
        bundle: &Bundle,
        stage: Stage,
        spec: &ResolvedSpec,
        targets: PixelTargets,
        start: &Array4<f32>,
    ) -> Result<PixelStep, RunError> {
        let kind = if stage == Stage::Refine {
            "refine"
        } else {
            "pixel"
        };
        // A spec that asks for more rules than the bundle's graphs take, or another loss.
        let graph = bundle
            .rule_variant(
                kind,
                start.shape()[3],
                spec.loss.as_str(),
                targets.style.rules.len(),
            )
            .input_fault()?;
        let style = targets.style.for_graph(bundle, &graph, spec.loss)?;
        // The specular map is not optimised per pixel: under one light a photo cannot tell F0
        // from albedo, and a free per-channel F0 paints coloured highlights.
        let specular = start
            .slice(ndarray::s![0, 6..9, .., ..])
            .iter()
            .copied()
            .collect();
        // No normal leans further than the input's steepest (within 0.7..0.95): see `limit_tilt`.
        let max_tilt = material::steepest_tilt(&targets.reference).clamp(0.7, 0.95);
        let w = &spec.weights;
        let res = start.shape()[3];
        let plane = res * res;
        let reference = targets.reference.as_standard_layout();
        let reference_chroma = material::chroma::chroma(
            &reference.as_slice().expect("standard layout")[..3 * plane],
            plane,
        );
        let chroma_radius = material::chroma::radius_for(w.chroma_scale, res);
        // Changing from the reference's fine colour to the photos' takes at most both.
        let chroma_allowed = targets.chroma_allowed
            + material::chroma::fine_spread(&reference_chroma, res, chroma_radius);
        Ok(PixelStep {
            graph,
            stage,
            reference: targets.reference,
            content: targets.content,
            style,
            light: LightInputs::from_spec(&spec.light),
            weights: StyleWeights::from_spec(w),
            reference_weight: [w.reference],
            smooth_weight: [w.normal_smoothness],
            seed: spec.seed,
            resolution: start.shape()[3],
            shift_multiple: bundle.info.sampling.pixel_shift_multiple,
            specular,
            max_tilt,
            reference_chroma,
            chroma_radius,
            chroma_allowed,
        })
    }
}

impl Step for PixelStep {
    type Varying = PixelVarying;

    fn graph(&self) -> &str {
        &self.graph
    }

    /// A new origin each step, so no pixel is always next to the rendering's border.
    fn varying(&self, it: u32) -> PixelVarying {
        let (stage, it) = (self.stage.id(), it as u64);
        let shift = WrapShift::draw(self.seed, stage, it, self.resolution, self.shift_multiple);
        PixelVarying {
            style: self.style.step_in_view(self.seed, stage, it, Some(shift)),
            shift: shift.input(),
        }
    }

    fn inputs<'a>(
        &'a self,
        vars: &'a Variables,
        v: &'a PixelVarying,
    ) -> anyhow::Result<Vec<(&'a str, Input<'a>)>> {
        let mut inputs = vars.inputs()?;
        inputs.push(("reference_maps", view4(&self.reference)));
        inputs.extend(self.light.inputs());
        inputs.push(("content_target", Input::F32(self.content.view())));
        inputs.extend(v.style.inputs()?);
        inputs.extend(self.weights.inputs()?);
        inputs.push((
            "reference_weight",
            Input::f32(&self.reference_weight, &[1])?,
        ));
        inputs.push(("smooth_weight", Input::f32(&self.smooth_weight, &[1])?));
        inputs.push(("shift", Input::i64(&v.shift, &[2])?));
        Ok(inputs)
    }

    /// Maps stay in their value range, the albedo's chroma changes smoothly, normals stay off
    /// the horizon, and the specular channels as they started.
    fn project(&self, x: &mut [f32]) {
        let plane = self.resolution * self.resolution;
        for v in x.iter_mut() {
            *v = v.clamp(-1.0, 1.0);
        }
        material::chroma::limit_chroma_change(
            &mut x[..3 * plane],
            &self.reference_chroma,
            self.resolution,
            self.chroma_radius,
            self.chroma_allowed,
        );
        let (nx, ny) = x[3 * plane..5 * plane].split_at_mut(plane);
        material::limit_tilt(nx, ny, self.max_tilt);
        x[6 * plane..9 * plane].copy_from_slice(&self.specular);
    }
}
