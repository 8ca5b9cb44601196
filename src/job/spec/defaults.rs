//! The bundle's defaults: the manifest's `defaults` object, read once into typed values.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::{Light, LossKind, PriorKind, Stage, Weights};
use crate::job::resolution;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProjectionParams {
    pub iterations: u32,
    pub lr: f32,
    pub normal_weight_start: f32,
    pub normal_weight_end: f32,
    pub early_stop_loss: f32,
    pub vgg_weight: f32,
    pub render_weight: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferParams {
    pub iterations: u32,
    pub lr: f32,
    pub betas: [f32; 2],
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefineParams {
    pub iterations: u32,
    pub lr: f32,
    /// The resolution the refinement works at (the bundle's refine graphs are built for it).
    pub resolution: u32,
}

/// The manifest's refinement defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineDefaults {
    pub iterations: u32,
    pub lr: f32,
    /// The default output resolution.
    pub resolution: u32,
    /// Every resolution the bundle refines at: the manifest's top-level `refine_resolutions`
    /// (absent in bundles with one: `resolution`).
    #[serde(default, skip_deserializing)]
    pub resolutions: Vec<u32>,
}

impl RefineDefaults {
    pub fn offered(&self) -> Vec<u32> {
        if self.resolutions.is_empty() {
            vec![self.resolution]
        } else {
            self.resolutions.clone()
        }
    }
}

/// How a job prepares its inputs. Absent (older manifests, specs stored by older servers): all
/// off, which is how those ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Prepare {
    /// Input maps replaced by their periodic component, so the result tiles even when they do not.
    #[serde(default)]
    pub tileable: bool,
    /// The photos' own large-scale lighting (a flash's bright centre) replaced by the renderer's.
    #[serde(default)]
    pub even_lighting: bool,
    /// Per-pixel stages start from (and are held to) the input with its albedo moved to the
    /// photo's CIELab mean and spread.
    #[serde(default)]
    pub match_colour: bool,
}

/// The manifest's `defaults`. Unknown keys are ignored so newer bundles still load.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Defaults {
    pub projection: ProjectionParams,
    pub transfer: TransferParams,
    pub pixel: Stage,
    pub refine: RefineDefaults,
    /// Refinement for specs that do not mention `refine` (missing in older manifests: off).
    #[serde(default)]
    pub refine_by_default: bool,
    pub weights: Weights,
    /// Name of the default light preset.
    pub light: String,
    pub loss: LossKind,
    pub prior: PriorKind,
    pub preview_every: u32,
    pub max_rules: u32,
    pub light_presets: BTreeMap<String, Light>,
    #[serde(default)]
    pub prepare: Prepare,
    /// The generator's resolution (the manifest's top-level `resolution`).
    #[serde(skip)]
    pub generator_resolution: u32,
    /// The largest side a job returns its maps at: the server's `--max-output-resolution`.
    #[serde(skip)]
    pub max_output_resolution: u32,
}

impl Defaults {
    /// Read `defaults` from a bundle manifest and check it is usable.
    pub fn from_manifest(manifest: &Value) -> anyhow::Result<Defaults> {
        let v = manifest
            .get("defaults")
            .ok_or_else(|| anyhow::anyhow!("the bundle manifest has no `defaults` object"))?;
        let mut d: Defaults = serde_path_to_error::deserialize(v)
            .map_err(|e| anyhow::anyhow!("manifest `defaults.{}`: {}", e.path(), e.inner()))?;
        d.generator_resolution = manifest
            .get("resolution")
            .and_then(Value::as_u64)
            .ok_or_else(|| anyhow::anyhow!("the bundle manifest has no `resolution`"))?
            as u32;
        d.max_output_resolution = resolution::DEFAULT_MAX_OUTPUT;
        d.refine.resolutions = manifest
            .get("refine_resolutions")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|v| v.as_u64().map(|r| r as u32))
                    .collect()
            })
            .unwrap_or_default();
        if !d.light_presets.contains_key(&d.light) {
            anyhow::bail!(
                "manifest `defaults.light` names the preset `{}`, which `light_presets` lacks",
                d.light
            );
        }
        if d.max_rules == 0 {
            anyhow::bail!("manifest `defaults.max_rules` is 0");
        }
        Ok(d)
    }
}
