//! The job spec: what a user submits (`user.rs`), the bundle's defaults (`defaults.rs`), and
//! their resolution into a complete, validated `ResolvedSpec` (`resolve.rs`); here the values all
//! three share, the resolved spec and the spec's errors.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use crate::material::{MapFormat, NormalConvention};

mod defaults;
mod resolve;
mod user;

pub use defaults::{
    Defaults, Prepare, ProjectionParams, RefineDefaults, RefineParams, TransferParams,
};
pub use resolve::{resolve, MAX_SEED};
pub use user::{
    parse, AnimationSpec, JobSpec, NormalsSpec, OutputsSpec, PrepareSpec, RefineSpec, StageSpec,
    WeightsSpec,
};

/// Largest iteration count accepted for any stage: far beyond any useful run, small enough that a
/// typo cannot occupy a worker for weeks.
pub const MAX_ITERATIONS: u32 = 100_000;

// ---------------------------------------------------------------------------------------------
// Shared value types (user spec, defaults and resolved spec).

/// Container of the relit animation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AnimationFormat {
    /// Animated PNG: lossless, shown by every browser, read by the `png` crate.
    Apng,
    /// Animated WebP (lossless frames).
    Webp,
}

impl AnimationFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            AnimationFormat::Apng => "apng",
            AnimationFormat::Webp => "webp",
        }
    }
}

/// The relit animation a job writes: `frames` renderings of the output under a light orbiting
/// the material's centre at the job light's height, `radius` from the centre's vertical axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Animation {
    pub frames: u32,
    pub format: AnimationFormat,
    pub radius: f32,
}

/// Frames of an animation when the spec does not say.
pub const DEFAULT_ANIMATION_FRAMES: u32 = 24;
/// Most frames: enough for a smooth orbit, few enough that the renderings stay a small part of
/// a job.
pub const MAX_ANIMATION_FRAMES: u32 = 360;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossKind {
    Wasserstein,
    Cramer,
}

impl LossKind {
    pub fn as_str(self) -> &'static str {
        match self {
            LossKind::Wasserstein => "wasserstein",
            LossKind::Cramer => "cramer",
        }
    }
}

/// What is optimised: the generator's latent (`gan`, output stays on the learned manifold and
/// tileable) or the map pixels directly (`pixel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PriorKind {
    Gan,
    Pixel,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LightKind {
    /// Point light at `position`.
    Point,
    /// Directional light coming from direction `position`.
    Dir,
}

impl LightKind {
    pub fn as_str(self) -> &'static str {
        match self {
            LightKind::Point => "point",
            LightKind::Dir => "dir",
        }
    }
}

/// "Material pixels labelled `material_label` take the look of the pixels of target `target`
/// labelled `target_label`."
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rule {
    pub material_label: u8,
    pub target: u32,
    pub target_label: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Light {
    pub kind: LightKind,
    pub position: [f32; 3],
    pub camera: [f32; 3],
    pub power: [f32; 3],
    pub size: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    pub style: f32,
    pub content: f32,
    /// One weight per style slot of the bundle (manifest `style_slots`).
    pub style_layers: Vec<f32>,
    pub normal_smoothness: f32,
    pub reference: f32,
    /// Side, as a fraction of the map's, of the box below which a per-pixel stage changes the
    /// albedo's chroma only as much as the photos' own varies (`material::chroma`); 0 = no limit,
    /// which is also what manifests and stored specs from before it read: how they ran.
    #[serde(default)]
    pub chroma_scale: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub iterations: u32,
    pub lr: f32,
}

/// A job's webhook: the URL and the event kinds it gets.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WebhookTarget {
    pub url: String,
    pub events: Vec<String>,
}

/// The job event kinds a webhook can ask for (the kinds of `GET /jobs/{id}/events`).
pub const WEBHOOK_EVENTS: &[&str] = &["state", "progress", "preview", "end"];

/// Longest webhook URL accepted.
pub const MAX_WEBHOOK_URL: usize = 2048;

// ---------------------------------------------------------------------------------------------
// The complete spec a job runs with; stored with the job so a resumed job runs identically.

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResolvedSpec {
    pub projection: ProjectionParams,
    /// The appearance stage. With `prior: pixel` its defaults come from the bundle's `pixel`
    /// defaults (a user-given `transfer` still applies).
    pub transfer: TransferParams,
    pub refine: Option<RefineParams>,
    pub loss: LossKind,
    pub prior: PriorKind,
    pub light: Light,
    pub weights: Weights,
    /// Empty = one rule covering the whole material, taking the look of all of target 0.
    pub rules: Vec<Rule>,
    pub num_targets: u32,
    pub seed: u64,
    pub normals: Normals,
    pub formats: Vec<MapFormat>,
    /// Write a preview every N iterations (0 = never).
    pub preview_every: u32,
    #[serde(default)]
    pub prepare: Prepare,
    /// Side in pixels of the output maps: the uploaded maps' (`job::resolution`), 0 in specs
    /// stored by older servers, whose outputs were at the working resolution.
    #[serde(default)]
    pub output_resolution: u32,
    /// Side in pixels the optimisation works at, and of the renderings: the refinement's
    /// resolution, or the generator's without refinement (absent in specs stored by older
    /// servers: `output_resolution`).
    #[serde(default)]
    pub working_resolution: u32,
    /// The uploaded maps whose size differs from the output's, resampled to it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resampled_maps: Vec<String>,
    /// Where the job's events are delivered; absent without a webhook.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub webhook: Option<WebhookTarget>,
    /// The relit animation, when asked for (absent in specs stored by older servers: none).
    #[serde(default)]
    pub animation: Option<Animation>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Normals {
    pub input: NormalConvention,
    pub output: NormalConvention,
}

impl ResolvedSpec {
    /// The working resolution, also for specs stored before it was a field of its own.
    pub fn working(&self) -> u32 {
        if self.working_resolution > 0 {
            self.working_resolution
        } else {
            self.output_resolution
        }
    }

    /// The output resolution, also for specs stored before outputs came back at the maps' size.
    pub fn output(&self) -> u32 {
        if self.output_resolution > 0 {
            self.output_resolution
        } else {
            self.working()
        }
    }

    /// Iterations of every stage that will run, for progress totals and ETAs.
    pub fn total_iterations(&self) -> u64 {
        let projection = if self.prior == PriorKind::Gan {
            self.projection.iterations
        } else {
            0
        };
        projection as u64
            + self.transfer.iterations as u64
            + self.refine.map_or(0, |r| r.iterations as u64)
    }
}

// ---------------------------------------------------------------------------------------------
// What the uploads offer, as far as the spec is concerned.

/// The uploaded inputs that rules refer to: how many targets, and the labels in each mask.
#[derive(Debug, Clone, Default)]
pub struct InputSummary {
    pub num_targets: u32,
    /// Labels present in `material_mask`, when one was uploaded.
    pub material_labels: Option<BTreeSet<u8>>,
    /// Labels present in `target_mask<i>`, by target index, for the masks uploaded.
    pub target_labels: BTreeMap<u32, BTreeSet<u8>>,
    /// Width and height of each uploaded map, by name (`albedo`, `normal`, ...).
    pub map_sizes: BTreeMap<String, (u32, u32)>,
}

/// What kind of problem a spec has; decides the API error code.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpecErrorKind {
    /// Not valid JSON, wrong type, or a value out of range.
    Invalid,
    /// A key the spec does not know.
    UnknownField,
    /// An upload the spec needs is missing (e.g. a mask for a rule).
    MissingInput,
}

/// A spec problem, naming the field (`spec.transfer.lr`, `material_mask`, ...).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{field}`: {message}")]
pub struct SpecError {
    pub kind: SpecErrorKind,
    pub field: String,
    pub message: String,
}

impl SpecError {
    pub(super) fn invalid(field: impl Into<String>, message: impl Into<String>) -> SpecError {
        SpecError {
            kind: SpecErrorKind::Invalid,
            field: field.into(),
            message: message.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn defaults() -> Defaults {
        let manifest = serde_json::json!({"resolution": 64, "refine_resolutions": [256, 512], "defaults": {
            "projection": {"iterations": 1000, "lr": 0.08, "normal_weight_start": 10.0, "normal_weight_end": 1.0, "early_stop_loss": 0.02, "vgg_weight": 0.001, "render_weight": 1.0},
            "transfer": {"iterations": 500, "lr": 0.02, "betas": [0.9, 0.999]},
            "pixel": {"iterations": 500, "lr": 0.01}, "refine": {"iterations": 100, "lr": 0.005, "resolution": 256},
            "weights": {"style": 1.0, "content": 1.0, "style_layers": [5,5,5,0.5,5,5,5,5], "normal_smoothness": 0.1, "reference": 0.1},
            "light": "point", "loss": "wasserstein", "prior": "gan", "preview_every": 50, "max_rules": 4,
            "light_presets": {"point": {"kind":"point","position":[0,0,25],"camera":[0,0,25],"power":[3300,3300,3300],"size":30},
                              "dir": {"kind":"dir","position":[0,0,1],"camera":[0,0,2],"power":[3.0, 3.0, 3.0],"size":1}}}});
        Defaults::from_manifest(&manifest).unwrap()
    }

    fn one_target() -> InputSummary {
        InputSummary {
            num_targets: 1,
            ..Default::default()
        }
    }

    fn resolve_json(json: &str, inputs: &InputSummary) -> Result<ResolvedSpec, SpecError> {
        resolve(&parse(json.as_bytes())?, &defaults(), inputs, || 7)
    }

    #[test]
    fn empty_spec_takes_every_default() {
        let r = resolve_json("", &one_target()).unwrap();
        assert_eq!(r.projection.iterations, 1000);
        assert_eq!(r.transfer.iterations, 500);
        assert_eq!(r.transfer.betas, [0.9, 0.999]);
        assert_eq!(r.refine, None);
        assert_eq!(r.light.kind, LightKind::Point);
        assert_eq!(r.light.size, 30.0);
        assert_eq!(r.seed, 7);
        assert_eq!(r.formats, vec![MapFormat::Png8]);
        assert!(r.rules.is_empty());
        assert_eq!(r.total_iterations(), 1500);
    }

    #[test]
    fn refine_by_default_applies_only_when_the_spec_is_silent() {
        let mut d = defaults();
        d.refine_by_default = true;
        let run = |json: &str| {
            resolve(&parse(json.as_bytes()).unwrap(), &d, &one_target(), || 7).unwrap()
        };
        assert_eq!(
            run("{}").refine.map(|r| (r.iterations, r.resolution)),
            Some((100, 256))
        );
        assert_eq!(run(r#"{"refine": null}"#).refine, None, "null turns it off");
        assert_eq!(
            run(r#"{"refine": {"iterations": 3}}"#)
                .refine
                .unwrap()
                .iterations,
            3
        );
        // Without the flag, silence means off and null is accepted.
        assert_eq!(
            resolve_json(r#"{"refine": null}"#, &one_target())
                .unwrap()
                .refine,
            None
        );
    }

    #[test]
    fn refine_resolution_is_one_the_bundle_offers() {
        let res = |json: &str| resolve_json(json, &one_target()).map(|r| r.output_resolution);
        assert_eq!(res(r#"{"refine": {}}"#).unwrap(), 256, "the default");
        assert_eq!(res(r#"{"refine": {"resolution": 512}}"#).unwrap(), 512);
        assert_eq!(res(r#"{"refine": null}"#).unwrap(), 64, "the generator's");
        let e = res(r#"{"refine": {"resolution": 1024}}"#).unwrap_err();
        assert_eq!(e.field, "spec.refine.resolution");
        assert!(e.message.contains("256 or 512"), "{}", e.message);
    }

    #[test]
    fn user_values_override_and_refine_is_enabled_by_presence() {
        let r = resolve_json(
            r#"{"transfer": {"lr": 0.004}, "refine": {}, "light": {"kind": "dir", "power": 2}, "seed": 3,
                "prior": "pixel", "outputs": {"formats": ["exr", "png16", "exr"]}, "normals": {"input": "directx"}}"#,
            &one_target(),
        )
        .unwrap();
        assert_eq!(r.transfer.lr, 0.004);
        assert_eq!(
            r.transfer.iterations, 500,
            "pixel prior takes its iterations from defaults.pixel"
        );
        assert_eq!(r.refine.unwrap().resolution, 256);
        assert_eq!(r.light.power, [2.0; 3]);
        assert_eq!(r.light.camera, [0.0, 0.0, 2.0]);
        assert_eq!(r.formats, vec![MapFormat::Exr, MapFormat::Png16]);
        assert_eq!(r.normals.input, NormalConvention::DirectX);
        assert_eq!(r.normals.output, NormalConvention::OpenGl);
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (r#"{"transfer": {"lr": 2}}"#, "spec.transfer.lr"),
            (r#"{"transfer": {"lr": 0}}"#, "spec.transfer.lr"),
            (
                r#"{"projection": {"iterations": 100001}}"#,
                "spec.projection.iterations",
            ),
            (
                r#"{"projection": {"iterations": -1}}"#,
                "spec.projection.iterations",
            ),
            (
                r#"{"weights": {"style_layers": [1, 2]}}"#,
                "spec.weights.style_layers",
            ),
            (r#"{"weights": {"content": -1}}"#, "spec.weights.content"),
            (r#"{"light": {"size": 0}}"#, "spec.light.size"),
            (r#"{"light": {"power": "x"}}"#, "spec.light.power"),
            (r#"{"light": "spot"}"#, "spec.light"),
            (r#"{"loss": "l2"}"#, "spec.loss"),
            (
                r#"{"outputs": {"formats": ["tiff"]}}"#,
                "spec.outputs.formats[0]",
            ),
            (r#"{"num_targets": 2}"#, "spec.num_targets"),
            (
                r#"{"rules": [{"material_label": 0, "target": 0, "target_label": 0}]}"#,
                "material_mask",
            ),
            (r#"[1]"#, "spec"),
        ];
        for (json, field) in cases {
            let e = resolve_json(json, &one_target()).unwrap_err();
            assert_eq!(e.field, field, "{json}: {e}");
        }
        let e =
            resolve_json(r#"{"transfer": {"lr": 0.1, "steps": 3}}"#, &one_target()).unwrap_err();
        assert_eq!(
            (e.kind, e.field.as_str()),
            (SpecErrorKind::UnknownField, "spec.transfer.steps")
        );
    }

    #[test]
    fn rules_are_checked_against_masks() {
        let inputs = InputSummary {
            num_targets: 2,
            material_labels: Some([0, 255].into()),
            target_labels: [(0, [0].into()), (1, [0, 128].into())].into(),
            ..Default::default()
        };
        let ok = resolve_json(
            r#"{"labels": {"0": [0, 0], "255": [1, 128]}, "num_targets": 2}"#,
            &inputs,
        )
        .unwrap();
        assert_eq!(ok.rules.len(), 2);
        assert_eq!(
            ok.rules[1],
            Rule {
                material_label: 255,
                target: 1,
                target_label: 128
            }
        );

        let e = resolve_json(r#"{"labels": {"0": [0, 9]}}"#, &inputs).unwrap_err();
        assert_eq!(e.field, "spec.labels.0.target_label");
        let e = resolve_json(
            r#"{"rules": [{"material_label": 7, "target": 0, "target_label": 0}]}"#,
            &inputs,
        )
        .unwrap_err();
        assert_eq!(e.field, "spec.rules[0].material_label");
        let e = resolve_json(
            r#"{"rules": [{"material_label": 0, "target": 2, "target_label": 0}]}"#,
            &inputs,
        )
        .unwrap_err();
        assert_eq!(e.field, "spec.rules[0].target");
        let e = resolve_json("{}", &inputs).unwrap_err();
        assert_eq!(e.field, "material_mask");
        let five: Vec<String> = (0..5)
            .map(|i| format!(r#"{{"material_label": {i}, "target": 0, "target_label": 0}}"#))
            .collect();
        let e =
            resolve_json(&format!(r#"{{"rules": [{}]}}"#, five.join(",")), &inputs).unwrap_err();
        assert_eq!(e.field, "spec.rules");

        let no_target_mask = InputSummary {
            target_labels: BTreeMap::new(),
            ..inputs.clone()
        };
        let e = resolve_json(r#"{"labels": {"0": [1, 0]}}"#, &no_target_mask).unwrap_err();
        assert_eq!(
            (e.kind, e.field.as_str()),
            (SpecErrorKind::MissingInput, "target_mask1")
        );
    }

    #[test]
    fn animation_is_asked_for_by_presence() {
        let run = |json: &str| resolve_json(json, &one_target()).map(|r| r.animation);
        assert_eq!(run("{}").unwrap(), None);
        assert_eq!(run(r#"{"animation": null}"#).unwrap(), None);
        assert_eq!(
            run(r#"{"animation": {}}"#).unwrap(),
            Some(Animation {
                frames: DEFAULT_ANIMATION_FRAMES,
                format: AnimationFormat::Apng,
                radius: 12.5
            }),
            "a point light straight above orbits at half its height"
        );
        let a = run(r#"{"light": "dir", "animation": {"frames": 8, "format": "webp"}}"#)
            .unwrap()
            .unwrap();
        assert_eq!(
            (a.frames, a.format, a.radius),
            (8, AnimationFormat::Webp, 0.5)
        );
        let a = run(r#"{"light": {"position": [3, 4, 2]}, "animation": {"radius": 7}}"#)
            .unwrap()
            .unwrap();
        assert_eq!(a.radius, 7.0);
        let a = run(r#"{"light": {"position": [3, 4, 2]}, "animation": {}}"#)
            .unwrap()
            .unwrap();
        assert_eq!(a.radius, 5.0, "the light's own distance from the axis");
        for (json, field) in [
            (r#"{"animation": {"frames": 1}}"#, "spec.animation.frames"),
            (r#"{"animation": {"frames": 361}}"#, "spec.animation.frames"),
            (r#"{"animation": {"radius": 0}}"#, "spec.animation.radius"),
            (
                r#"{"animation": {"format": "gif"}}"#,
                "spec.animation.format",
            ),
            (r#"{"animation": 3}"#, "spec.animation"),
        ] {
            assert_eq!(run(json).unwrap_err().field, field, "{json}");
        }
        let e = run(r#"{"animation": {"fps": 3}}"#).unwrap_err();
        assert_eq!(
            (e.kind, e.field.as_str()),
            (SpecErrorKind::UnknownField, "spec.animation.fps")
        );
    }

    #[test]
    fn resolved_spec_round_trips() {
        let r = resolve_json(
            r#"{"refine": {"iterations": 5}, "animation": {"frames": 3}}"#,
            &one_target(),
        )
        .unwrap();
        let back: ResolvedSpec = serde_json::from_value(serde_json::to_value(&r).unwrap()).unwrap();
        assert_eq!(back, r);
    }
}
