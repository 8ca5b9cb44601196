//! The job spec a user submits, the bundle defaults, and their resolution into a complete, validated `ResolvedSpec`.

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::resolution;
use crate::material::{MapFormat, NormalConvention};

/// Largest iteration count accepted for any stage: far beyond any useful run, small enough that a
/// typo cannot occupy a worker for weeks.
pub const MAX_ITERATIONS: u32 = 100_000;

// ---------------------------------------------------------------------------------------------
// What the user sends. Every field is optional; unknown fields are errors so typos are caught.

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
    pub grain: Option<f32>,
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
struct LightSpec {
    kind: Option<LightKind>,
    position: Option<[f32; 3]>,
    camera: Option<[f32; 3]>,
    power: Option<Power>,
    size: Option<f32>,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(untagged)]
enum Power {
    Gray(f32),
    Rgb([f32; 3]),
}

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
    /// Side, as a fraction of the map's, of the box over which a per-pixel stage's change of the
    /// albedo's chroma is averaged (`material::chroma`); 0 = per pixel. Absent in manifests and
    /// stored specs from before it: `DEFAULT_CHROMA_SCALE` and 0 alike would change old results,
    /// so stored specs read 0, which is how they ran.
    #[serde(default)]
    pub chroma_scale: f32,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub iterations: u32,
    pub lr: f32,
}

// ---------------------------------------------------------------------------------------------
// Bundle defaults: the manifest's `defaults` object.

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
    /// Output resolution of the refinement (the bundle's refine graphs are built for it).
    pub resolution: u32,
    /// Grain added to the refinement's start, as a multiple of the photos' own spread in the band
    /// the previous stage could not hold: a flat start gives the style loss nothing to shape,
    /// and it then draws ripples. 0 = none (and in specs stored before it).
    #[serde(default)]
    pub grain: f32,
}

/// The manifest's refinement defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineDefaults {
    pub iterations: u32,
    pub lr: f32,
    /// `RefineParams::grain` (absent in older manifests: none).
    #[serde(default)]
    pub grain: f32,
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

/// The spec's webhook, checked for form only: whether the server may call the host is the job
/// service's decision (it resolves the name).
fn resolve_webhook(spec: &JobSpec) -> Result<Option<WebhookTarget>, SpecError> {
    let Some(url) = &spec.webhook else {
        if spec.webhook_events.is_some() {
            return Err(SpecError::invalid(
                "spec.webhook_events",
                "needs `webhook`, the URL to deliver the events to",
            ));
        }
        return Ok(None);
    };
    let bad = |m: &str| SpecError::invalid("spec.webhook", m);
    if url.len() > MAX_WEBHOOK_URL {
        return Err(bad(&format!("is longer than {MAX_WEBHOOK_URL} characters")));
    }
    let parsed = url::Url::parse(url).map_err(|e| bad(&format!("is not a URL ({e})")))?;
    if !matches!(parsed.scheme(), "http" | "https") {
        return Err(bad("must be an http:// or https:// URL"));
    }
    if parsed.host_str().is_none_or(str::is_empty) {
        return Err(bad("has no host"));
    }
    if !parsed.username().is_empty() || parsed.password().is_some() {
        return Err(bad("must not carry a user name or password"));
    }
    let events = match &spec.webhook_events {
        None => vec!["end".to_string()],
        Some(list) if list.is_empty() => {
            return Err(SpecError::invalid(
                "spec.webhook_events",
                "must name at least one of `state`, `progress`, `preview`, `end`",
            ))
        }
        Some(list) => {
            let mut seen: Vec<String> = Vec::new();
            for (i, e) in list.iter().enumerate() {
                if !WEBHOOK_EVENTS.contains(&e.as_str()) {
                    return Err(SpecError::invalid(
                        format!("spec.webhook_events[{i}]"),
                        "unknown event kind; use `state`, `progress`, `preview` or `end`",
                    ));
                }
                if !seen.contains(e) {
                    seen.push(e.clone());
                }
            }
            seen
        }
    };
    Ok(Some(WebhookTarget {
        url: parsed.to_string(),
        events,
    }))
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
fn strip_position(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

/// Largest seed: integers above 2^53 - 1 do not survive a JavaScript (double) round trip.
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// Fill every value of `spec` from `defaults`, check ranges, and check the rules against the
/// uploaded masks. `random_seed` is used when the spec has no seed.
pub fn resolve(
    spec: &JobSpec,
    defaults: &Defaults,
    inputs: &InputSummary,
    random_seed: impl FnOnce() -> u64,
) -> Result<ResolvedSpec, SpecError> {
    let prior = spec.prior.unwrap_or(defaults.prior);
    if spec.seed.is_some_and(|s| s > MAX_SEED) {
        return Err(SpecError::invalid(
            "spec.seed",
            format!(
                "must be at most 2^53 - 1 = {MAX_SEED}, so every JSON client reads it back exactly"
            ),
        ));
    }

    let proj = spec.projection.clone().unwrap_or_default();
    let projection = ProjectionParams {
        iterations: iterations(
            "spec.projection.iterations",
            proj.iterations,
            defaults.projection.iterations,
        )?,
        lr: lr("spec.projection.lr", proj.lr, defaults.projection.lr)?,
        ..defaults.projection.clone()
    };

    let stage_defaults = match prior {
        PriorKind::Gan => Stage {
            iterations: defaults.transfer.iterations,
            lr: defaults.transfer.lr,
        },
        PriorKind::Pixel => defaults.pixel,
    };
    let tr = spec.transfer.clone().unwrap_or_default();
    let transfer = TransferParams {
        iterations: iterations(
            "spec.transfer.iterations",
            tr.iterations,
            stage_defaults.iterations,
        )?,
        lr: lr("spec.transfer.lr", tr.lr, stage_defaults.lr)?,
        betas: defaults.transfer.betas,
    };

    let refine_default = RefineSpec::default();
    let refine = match &spec.refine {
        None if defaults.refine_by_default => Some(&refine_default),
        None | Some(None) => None,
        Some(Some(r)) => Some(r),
    };
    let refine = match refine {
        None => None,
        Some(r) => Some(RefineParams {
            iterations: iterations(
                "spec.refine.iterations",
                r.iterations,
                defaults.refine.iterations,
            )?,
            lr: lr("spec.refine.lr", r.lr, defaults.refine.lr)?,
            resolution: refine_resolution(r.resolution, &defaults.refine)?,
            grain: match r.grain.unwrap_or(defaults.refine.grain) {
                g if (0.0..=4.0).contains(&g) => g,
                g => {
                    return Err(SpecError::invalid(
                        "spec.refine.grain",
                        format!("{g} is out of range; use 0 (none) to 4"),
                    ))
                }
            },
        }),
    };

    let working_resolution = refine.map_or(defaults.generator_resolution, |r| r.resolution);
    let sizes = resolution::output_sizes(
        &inputs.map_sizes,
        spec.outputs.as_ref().and_then(|o| o.resolution),
        working_resolution,
        defaults.max_output_resolution,
    )?;

    let light = resolve_light(spec.light.as_ref(), defaults)?;
    let weights = resolve_weights(spec.weights.as_ref(), &defaults.weights)?;

    let preview_every = spec.preview_every.unwrap_or(defaults.preview_every);
    if preview_every > MAX_ITERATIONS {
        return Err(SpecError::invalid(
            "spec.preview_every",
            format!("must be between 0 and {MAX_ITERATIONS}"),
        ));
    }

    let formats = match spec.outputs.as_ref().and_then(|o| o.formats.clone()) {
        None => vec![MapFormat::Png8],
        Some(list) if list.is_empty() => {
            return Err(SpecError::invalid(
                "spec.outputs.formats",
                "must name at least one of `png8`, `png16`, `exr`",
            ))
        }
        Some(list) => {
            // Keep the user's order but drop repeats: each format is written once.
            let mut seen = Vec::new();
            for f in list {
                if !seen.contains(&f) {
                    seen.push(f);
                }
            }
            seen
        }
    };

    let normals = Normals {
        input: spec
            .normals
            .as_ref()
            .and_then(|n| n.input)
            .unwrap_or_default(),
        output: spec
            .normals
            .as_ref()
            .and_then(|n| n.output)
            .unwrap_or_default(),
    };

    let (rules, num_targets) = resolve_rules(spec, defaults, inputs)?;
    let animation = match &spec.animation {
        None => None,
        Some(a) => Some(resolve_animation(a, &light)?),
    };

    Ok(ResolvedSpec {
        projection,
        transfer,
        refine,
        loss: spec.loss.unwrap_or(defaults.loss),
        prior,
        light,
        weights,
        rules,
        num_targets,
        seed: spec.seed.unwrap_or_else(random_seed),
        normals,
        formats,
        preview_every,
        prepare: resolve_prepare(spec.prepare.as_ref(), defaults.prepare),
        output_resolution: sizes.output,
        working_resolution,
        resampled_maps: sizes.resampled,
        webhook: resolve_webhook(spec)?,
        animation,
    })
}

/// The orbit's radius defaults to the light's own distance from the vertical axis through the
/// material's centre, and to at least half its height, so a light straight above still moves
/// enough for the highlights to travel.
fn resolve_animation(a: &AnimationSpec, light: &Light) -> Result<Animation, SpecError> {
    let frames = a.frames.unwrap_or(DEFAULT_ANIMATION_FRAMES);
    if !(2..=MAX_ANIMATION_FRAMES).contains(&frames) {
        return Err(SpecError::invalid(
            "spec.animation.frames",
            format!("{frames} is out of range; use 2 to {MAX_ANIMATION_FRAMES}"),
        ));
    }
    let [x, y, z] = light.position;
    let radius = match a.radius {
        Some(r) if !(r.is_finite() && r > 0.0) => {
            return Err(SpecError::invalid(
                "spec.animation.radius",
                format!("{r} is out of range; the orbit's radius must be > 0"),
            ))
        }
        Some(r) => r,
        None => x.hypot(y).max(0.5 * z.abs()).max(f32::EPSILON),
    };
    if !radius.is_finite() {
        return Err(SpecError::invalid(
            "spec.animation.radius",
            "the light is too far out for a default orbit; give the radius",
        ));
    }
    Ok(Animation {
        frames,
        format: a.format.unwrap_or(AnimationFormat::Apng),
        radius,
    })
}

/// The refinement's resolution: the user's, if the bundle refines there, else the default.
fn refine_resolution(asked: Option<u32>, defaults: &RefineDefaults) -> Result<u32, SpecError> {
    let offered = defaults.offered();
    match asked {
        None => Ok(defaults.resolution),
        Some(r) if offered.contains(&r) => Ok(r),
        Some(r) => {
            let list: Vec<String> = offered.iter().map(|r| r.to_string()).collect();
            Err(SpecError::invalid(
                "spec.refine.resolution",
                format!("this bundle refines at {} px, not {r}", list.join(" or ")),
            ))
        }
    }
}

fn resolve_prepare(spec: Option<&PrepareSpec>, d: Prepare) -> Prepare {
    let s = spec.cloned().unwrap_or_default();
    Prepare {
        tileable: s.tileable.unwrap_or(d.tileable),
        even_lighting: s.even_lighting.unwrap_or(d.even_lighting),
        match_colour: s.match_colour.unwrap_or(d.match_colour),
    }
}

fn iterations(field: &str, given: Option<u32>, default: u32) -> Result<u32, SpecError> {
    let v = given.unwrap_or(default);
    if v > MAX_ITERATIONS {
        return Err(SpecError::invalid(
            field,
            format!("{v} is out of range; use 0 to {MAX_ITERATIONS}"),
        ));
    }
    Ok(v)
}

fn lr(field: &str, given: Option<f32>, default: f32) -> Result<f32, SpecError> {
    let v = given.unwrap_or(default);
    if !(v.is_finite() && v > 0.0 && v <= 1.0) {
        return Err(SpecError::invalid(
            field,
            format!("{v} is out of range; a learning rate must be > 0 and <= 1"),
        ));
    }
    Ok(v)
}

fn weight(field: &str, v: f32) -> Result<f32, SpecError> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(SpecError::invalid(
            field,
            format!("{v} is out of range; weights must be finite and >= 0"),
        ));
    }
    Ok(v)
}

fn resolve_weights(spec: Option<&WeightsSpec>, d: &Weights) -> Result<Weights, SpecError> {
    let s = spec.cloned().unwrap_or_default();
    let style_layers = match s.style_layers {
        None => d.style_layers.clone(),
        Some(list) => {
            if list.len() != d.style_layers.len() {
                return Err(SpecError::invalid(
                    "spec.weights.style_layers",
                    format!(
                        "needs {} numbers, one per style slot of the bundle; got {}",
                        d.style_layers.len(),
                        list.len()
                    ),
                ));
            }
            for (i, &w) in list.iter().enumerate() {
                weight(&format!("spec.weights.style_layers[{i}]"), w)?;
            }
            list
        }
    };
    Ok(Weights {
        style: weight("spec.weights.style", s.style.unwrap_or(d.style))?,
        content: weight("spec.weights.content", s.content.unwrap_or(d.content))?,
        style_layers,
        normal_smoothness: weight(
            "spec.weights.normal_smoothness",
            s.normal_smoothness.unwrap_or(d.normal_smoothness),
        )?,
        reference: weight("spec.weights.reference", s.reference.unwrap_or(d.reference))?,
        chroma_scale: match s.chroma_scale.unwrap_or(d.chroma_scale) {
            v if (0.0..=0.5).contains(&v) => v,
            v => {
                return Err(SpecError::invalid(
                    "spec.weights.chroma_scale",
                    format!("{v} is out of range; use 0 (per pixel) to 0.5 of the map's side"),
                ))
            }
        },
    })
}

fn preset<'a>(defaults: &'a Defaults, name: &str, field: &str) -> Result<&'a Light, SpecError> {
    defaults.light_presets.get(name).ok_or_else(|| {
        let names: Vec<&str> = defaults.light_presets.keys().map(String::as_str).collect();
        SpecError::invalid(
            field,
            format!(
                "unknown light preset `{name}`; use one of {}",
                names.join(", ")
            ),
        )
    })
}

fn resolve_light(spec: Option<&Value>, defaults: &Defaults) -> Result<Light, SpecError> {
    let light = match spec {
        None | Some(Value::Null) => preset(defaults, &defaults.light, "spec.light")?.clone(),
        Some(Value::String(name)) => preset(defaults, name, "spec.light")?.clone(),
        Some(obj @ Value::Object(_)) => {
            let s: LightSpec = serde_path_to_error::deserialize(obj).map_err(|e| {
                let path = e.path().to_string();
                let field = if path == "." { "spec.light".to_string() } else { format!("spec.light.{path}") };
                let inner = strip_position(&e.into_inner().to_string());
                let kind = if inner.starts_with("unknown field") { SpecErrorKind::UnknownField } else { SpecErrorKind::Invalid };
                let message = if inner.contains("untagged enum Power") {
                    "must be a number or an array of three numbers [r, g, b]".to_string()
                } else {
                    inner
                };
                SpecError { kind, field, message }
            })?;
            // Missing fields come from the preset of the same kind, so `{"kind": "dir", "power": 2}`
            // is a dimmer standard directional light.
            let kind = s.kind.unwrap_or(preset(defaults, &defaults.light, "spec.light")?.kind);
            let base = preset(defaults, kind.as_str(), "spec.light.kind")?;
            Light {
                kind,
                position: s.position.unwrap_or(base.position),
                camera: s.camera.unwrap_or(base.camera),
                power: match s.power {
                    None => base.power,
                    Some(Power::Gray(p)) => [p; 3],
                    Some(Power::Rgb(p)) => p,
                },
                size: s.size.unwrap_or(base.size),
            }
        }
        Some(_) => {
            return Err(SpecError::invalid(
                "spec.light",
                "must be a preset name (`point`, `dir`) or an object {kind, position, camera, power, size}",
            ))
        }
    };
    for (name, v) in [("position", light.position), ("camera", light.camera)] {
        if v.iter().any(|c| !c.is_finite()) {
            return Err(SpecError::invalid(
                format!("spec.light.{name}"),
                "must be three finite numbers",
            ));
        }
    }
    if light.kind == LightKind::Dir && light.position.iter().all(|&c| c == 0.0) {
        return Err(SpecError::invalid(
            "spec.light.position",
            "a directional light needs a non-zero direction",
        ));
    }
    if light.power.iter().any(|p| !(p.is_finite() && *p >= 0.0)) {
        return Err(SpecError::invalid(
            "spec.light.power",
            "must be finite and >= 0",
        ));
    }
    if !(light.size.is_finite() && light.size > 0.0) {
        return Err(SpecError::invalid(
            "spec.light.size",
            format!("{} is out of range; the plane size must be > 0", light.size),
        ));
    }
    Ok(light)
}

fn labels_list(set: &BTreeSet<u8>) -> String {
    set.iter()
        .map(|l| l.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Rules from `rules` or the research `labels` form, checked against targets and masks.
fn resolve_rules(
    spec: &JobSpec,
    defaults: &Defaults,
    inputs: &InputSummary,
) -> Result<(Vec<Rule>, u32), SpecError> {
    if spec.rules.is_some() && spec.labels.is_some() {
        return Err(SpecError::invalid(
            "spec.labels",
            "give either `rules` or `labels` (the config.json form), not both",
        ));
    }
    if let Some(n) = spec.num_targets {
        if n != inputs.num_targets {
            return Err(SpecError::invalid(
                "spec.num_targets",
                format!(
                    "says {n} target(s) but {} target image(s) were uploaded",
                    inputs.num_targets
                ),
            ));
        }
    }
    // (field prefix for messages, rule)
    let mut rules: Vec<(String, Rule)> = Vec::new();
    if let Some(list) = &spec.rules {
        for (i, r) in list.iter().enumerate() {
            rules.push((format!("spec.rules[{i}]"), *r));
        }
    }
    if let Some(labels) = &spec.labels {
        for (key, &(target, target_label)) in labels {
            let material_label: u8 = key.trim().parse().map_err(|_| {
                SpecError::invalid(
                    format!("spec.labels.{key}"),
                    "keys must be material label values 0 to 255",
                )
            })?;
            rules.push((
                format!("spec.labels.{key}"),
                Rule {
                    material_label,
                    target,
                    target_label,
                },
            ));
        }
    }

    let has_masks = inputs.material_labels.is_some() || !inputs.target_labels.is_empty();
    if rules.is_empty() {
        if has_masks {
            let field = if inputs.material_labels.is_some() {
                "material_mask".to_string()
            } else {
                format!(
                    "target_mask{}",
                    inputs.target_labels.keys().next().copied().unwrap_or(0)
                )
            };
            return Err(SpecError::invalid(
                field,
                "a label mask was uploaded but the spec has no rules; add `rules` (or `labels`) or leave the masks out",
            ));
        }
        if inputs.num_targets > 1 {
            return Err(SpecError::invalid(
                "spec.rules",
                format!("{} targets were uploaded; with more than one target, rules must say which target goes where", inputs.num_targets),
            ));
        }
        return Ok((Vec::new(), inputs.num_targets));
    }

    if rules.len() > defaults.max_rules as usize {
        let field = if spec.rules.is_some() {
            "spec.rules"
        } else {
            "spec.labels"
        };
        return Err(SpecError::invalid(
            field,
            format!(
                "{} rules given; this bundle supports at most {}",
                rules.len(),
                defaults.max_rules
            ),
        ));
    }
    let material_labels = inputs.material_labels.as_ref().ok_or_else(|| SpecError {
        kind: SpecErrorKind::MissingInput,
        field: "material_mask".into(),
        message:
            "the spec has rules, so a material_mask (label map of the material) must be uploaded"
                .into(),
    })?;
    let mut used_material_labels = BTreeSet::new();
    for (prefix, r) in &rules {
        if r.target >= inputs.num_targets {
            return Err(SpecError::invalid(
                format!("{prefix}.target"),
                format!(
                    "names target {} but only {} target(s) were uploaded (indices start at 0)",
                    r.target, inputs.num_targets
                ),
            ));
        }
        if !used_material_labels.insert(r.material_label) {
            return Err(SpecError::invalid(
                format!("{prefix}.material_label"),
                format!(
                    "material label {} appears in more than one rule",
                    r.material_label
                ),
            ));
        }
        if !material_labels.contains(&r.material_label) {
            return Err(SpecError::invalid(
                format!("{prefix}.material_label"),
                format!(
                    "label {} does not occur in material_mask (labels present: {})",
                    r.material_label,
                    labels_list(material_labels)
                ),
            ));
        }
        let target_labels = inputs
            .target_labels
            .get(&r.target)
            .ok_or_else(|| SpecError {
                kind: SpecErrorKind::MissingInput,
                field: format!("target_mask{}", r.target),
                message: format!(
                    "a rule uses target {}, so target_mask{} must be uploaded",
                    r.target, r.target
                ),
            })?;
        if !target_labels.contains(&r.target_label) {
            return Err(SpecError::invalid(
                format!("{prefix}.target_label"),
                format!(
                    "label {} does not occur in target_mask{} (labels present: {})",
                    r.target_label,
                    r.target,
                    labels_list(target_labels)
                ),
            ));
        }
    }
    Ok((
        rules.into_iter().map(|(_, r)| r).collect(),
        inputs.num_targets,
    ))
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
