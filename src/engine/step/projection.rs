//! The projection step: the generator's latent towards the input maps, their rendering and
//! their VGG features.

use ndarray::Array4;

use super::Step;
use crate::engine::graphs::view4;
use crate::engine::light::LightInputs;
use crate::engine::variables::Variables;
use crate::job::ResolvedSpec;
use crate::runtime::{Input, Outputs};

pub struct ProjectionStep {
    target_maps: Array4<f32>,
    /// The constant targets (`projection_features` of the input maps), by input name.
    targets: Outputs,
    target_names: Vec<String>,
    light: LightInputs,
    vgg_weight: [f32; 1],
    render_weight: [f32; 1],
    normal_weight: (f32, f32),
    iterations: u32,
}

impl ProjectionStep {
    /// `targets`: every projection target the graph takes (`projection_features` of
    /// `target_maps`), by input name.
    pub fn new(target_maps: Array4<f32>, targets: Outputs, spec: &ResolvedSpec) -> ProjectionStep {
        let mut target_names: Vec<String> = targets.0.keys().cloned().collect();
        target_names.sort();
        let p = &spec.projection;
        ProjectionStep {
            target_maps,
            targets,
            target_names,
            light: LightInputs::from_spec(&spec.light),
            vgg_weight: [p.vgg_weight],
            render_weight: [p.render_weight],
            normal_weight: (p.normal_weight_start, p.normal_weight_end),
            iterations: p.iterations,
        }
    }
}

impl Step for ProjectionStep {
    /// The weights of albedo, normal, roughness and specular in the map loss.
    type Varying = [f32; 4];

    fn graph(&self) -> &str {
        "projection"
    }

    /// The normal weight goes linearly from its start to its end value over the stage.
    fn varying(&self, it: u32) -> [f32; 4] {
        let t = if self.iterations > 1 {
            it as f32 / (self.iterations - 1) as f32
        } else {
            1.0
        };
        let (start, end) = self.normal_weight;
        [1.0, start + (end - start) * t, 1.0, 1.0]
    }

    fn inputs<'a>(
        &'a self,
        vars: &'a Variables,
        map_weights: &'a [f32; 4],
    ) -> anyhow::Result<Vec<(&'a str, Input<'a>)>> {
        let mut inputs = vars.inputs()?;
        inputs.push(("target_maps", view4(&self.target_maps)));
        for n in &self.target_names {
            inputs.push((n.as_str(), Input::F32(self.targets.0[n].view())));
        }
        inputs.extend(self.light.inputs());
        inputs.push(("map_weights", Input::f32(map_weights, &[4])?));
        inputs.push(("vgg_weight", Input::f32(&self.vgg_weight, &[1])?));
        inputs.push(("render_weight", Input::f32(&self.render_weight, &[1])?));
        Ok(inputs)
    }
}
