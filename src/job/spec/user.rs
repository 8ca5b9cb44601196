//! What the user sends. Every field is optional; unknown fields are errors so typos are caught.

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::Value;

use super::{AnimationFormat, LightKind, LossKind, PriorKind, Rule, SpecError, SpecErrorKind};
use crate::material::{MapFormat, NormalConvention};

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    pub projection: Option<StageSpec>,
    pub transfer: Option<StageSpec>,
    pub loss: Option<LossKind>,
    pub prior: Option<PriorKind>,
    /// Present (even `{}`) = per-pixel refinement on; null = off; absent = the bundle's
    /// `refine_by_default` (on for a bundle whose generator is below its output resolution).
    #[serde(default, deserialize_with = "present_or_null")]
    pub refine: Option<Option<RefineSpec>>,
    /// A preset name or an object; parsed by hand for field-precise errors.
    pub light: Option<Value>,
    pub weights: Option<WeightsSpec>,
    pub rules: Option<Vec<Rule>>,
    /// The research `config.json` form: material label -> [target index, target label].
    pub labels: Option<BTreeMap<String, (u32, u8)>>,
    pub num_targets: Option<u32>,
    pub seed: Option<u64>,
    pub normals: Option<NormalsSpec>,
    pub outputs: Option<OutputsSpec>,
    pub preview_every: Option<u32>,
    pub prepare: Option<PrepareSpec>,
    /// URL that gets the job's events (`webhook_events`, default `end`) as signed POSTs.
    pub webhook: Option<String>,
    pub webhook_events: Option<Vec<String>>,
    /// A relit animation of the result (the light orbiting the material); absent or null = none.
    pub animation: Option<AnimationSpec>,
}

/// The user's `animation` object; present (even `{}`) asks for the animation.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnimationSpec {
    pub frames: Option<u32>,
    pub format: Option<AnimationFormat>,
    pub radius: Option<f32>,
}

/// How the inputs are prepared before optimising (each defaults to the bundle's choice).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrepareSpec {
    pub tileable: Option<bool>,
    pub even_lighting: Option<bool>,
    pub match_colour: Option<bool>,
}

/// Keeps "null" apart from "absent": a present field (null included) becomes `Some(..)`.
fn present_or_null<'de, D, T>(de: D) -> Result<Option<Option<T>>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(de).map(Some)
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    pub iterations: Option<u32>,
    pub lr: Option<f32>,
}

/// The refinement stage: a stage's iterations and learning rate, and its output resolution
/// (one of the bundle's `refine_resolutions`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefineSpec {
    pub iterations: Option<u32>,
    pub lr: Option<f32>,
    pub resolution: Option<u32>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsSpec {
    pub style: Option<f32>,
    pub content: Option<f32>,
    pub style_layers: Option<Vec<f32>>,
    pub normal_smoothness: Option<f32>,
    pub reference: Option<f32>,
    pub chroma_scale: Option<f32>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalsSpec {
    pub input: Option<NormalConvention>,
    pub output: Option<NormalConvention>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputsSpec {
    pub formats: Option<Vec<MapFormat>>,
    /// Side of the returned maps, at most the uploaded maps' own (`job::resolution`).
    pub resolution: Option<u32>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct LightSpec {
    pub(super) kind: Option<LightKind>,
    pub(super) position: Option<[f32; 3]>,
    pub(super) camera: Option<[f32; 3]>,
    pub(super) power: Option<Power>,
    pub(super) size: Option<f32>,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(untagged)]
pub(super) enum Power {
    Gray(f32),
    Rgb([f32; 3]),
}

/// Parse the spec JSON (empty = all defaults), naming the offending path on error.
pub fn parse(json: &[u8]) -> Result<JobSpec, SpecError> {
    if json.iter().all(|b| b.is_ascii_whitespace()) {
        return Ok(JobSpec::default());
    }
    // serde would also read a struct from a JSON array (positionally); a spec is an object.
    if json.iter().find(|b| !b.is_ascii_whitespace()) != Some(&b'{') {
        let message = if std::str::from_utf8(json).is_err() {
            "is not UTF-8 text"
        } else {
            "must be a JSON object"
        };
        return Err(SpecError::invalid("spec", message));
    }
    let de = &mut serde_json::Deserializer::from_slice(json);
    let spec: JobSpec = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        // Segments serde could not name ("?") appear when the JSON itself is broken.
        let path = path
            .split(".?")
            .next()
            .unwrap_or("")
            .trim_start_matches('?')
            .to_string();
        let field = if path == "." || path.is_empty() {
            "spec".to_string()
        } else {
            format!("spec.{path}")
        };
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() {
            return SpecError::invalid("spec", format!("is not valid JSON: {inner}"));
        }
        let message = strip_position(&inner.to_string());
        let kind = if message.starts_with("unknown field") {
            SpecErrorKind::UnknownField
        } else {
            SpecErrorKind::Invalid
        };
        SpecError {
            kind,
            field,
            message,
        }
    })?;
    // One document: `{"seed":1}{"transfer":...}` must not pass with its second half ignored.
    de.end().map_err(|_| {
        SpecError::invalid(
            "spec",
            "has text after the JSON object; send exactly one JSON object",
        )
    })?;
    Ok(spec)
}

/// serde_json appends "at line 1 column 17"; the field path says more, so drop it.
pub(super) fn strip_position(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}
