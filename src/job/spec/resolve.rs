//! A user's spec and the bundle's defaults resolved into a complete, validated `ResolvedSpec`,
//! checked against what the uploads offer.

use std::collections::BTreeSet;

use serde_json::Value;

use super::user::{strip_position, LightSpec, Power};
use super::*;
use crate::job::resolution;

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
