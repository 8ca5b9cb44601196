//! Checking a submission before it is queued: upload names, image decoding, masks and the spec, all at once.

use std::collections::BTreeMap;

use bytes::Bytes;

use crate::job::spec::{self, Defaults, InputSummary, ResolvedSpec, SpecError};
use crate::material::{self, DecodeLimits, LabelMap, MapInputs, MaterialError, Sampling};

/// Most target photos one job may have; far above what the bundle's rule variants can use.
pub const MAX_TARGETS: u32 = 16;

pub const MAP_FIELDS: [&str; 4] = ["albedo", "normal", "roughness", "specular"];

/// What an upload field is, after aliases (`target` = `target0`, `mat_mask` = `material_mask`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum InputKind {
    Map(&'static str),
    Target(u32),
    MaterialMask,
    TargetMask(u32),
}

impl InputKind {
    /// The file name under the job's `inputs/` directory.
    pub fn canonical(&self) -> String {
        match self {
            InputKind::Map(m) => m.to_string(),
            InputKind::Target(i) => format!("target{i}"),
            InputKind::MaterialMask => "material_mask".into(),
            InputKind::TargetMask(i) => format!("target_mask{i}"),
        }
    }

    /// Parse an upload field name; `None` for names the API does not know.
    pub fn from_field(name: &str) -> Option<InputKind> {
        if let Some(m) = MAP_FIELDS.iter().find(|m| **m == name) {
            return Some(InputKind::Map(m));
        }
        match name {
            "target" => return Some(InputKind::Target(0)),
            "material_mask" | "mat_mask" => return Some(InputKind::MaterialMask),
            "target_mask" => return Some(InputKind::TargetMask(0)),
            _ => {}
        }
        if let Some(n) = name.strip_prefix("target_mask") {
            return index(n).map(InputKind::TargetMask);
        }
        if let Some(n) = name.strip_prefix("target") {
            return index(n).map(InputKind::Target);
        }
        None
    }
}

/// "0", "1", ... "15": no signs, no leading zeros, below MAX_TARGETS.
fn index(s: &str) -> Option<u32> {
    if s.is_empty() || (s.len() > 1 && s.starts_with('0')) || !s.bytes().all(|b| b.is_ascii_digit())
    {
        return None;
    }
    s.parse().ok().filter(|&i| i < MAX_TARGETS)
}

/// One uploaded part.
#[derive(Debug, Clone)]
pub struct Upload {
    pub field: String,
    pub bytes: Bytes,
}

/// A submission that passed every check: the resolved spec and the inputs to store, by
/// canonical name.
#[derive(Debug, Clone)]
pub struct ValidatedJob {
    pub spec: ResolvedSpec,
    pub inputs: Vec<(String, Bytes)>,
}

#[derive(Debug, thiserror::Error)]
pub enum IntakeError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error(transparent)]
    Image(#[from] MaterialError),
    #[error("`{field}`: {message}")]
    UnknownField { field: String, message: String },
    #[error("`{field}`: uploaded twice (`target` and `target0` are the same field, as are `target_mask` and `target_mask0`)")]
    DuplicateField { field: String },
    #[error("`{field}`: {message}")]
    MissingField { field: String, message: String },
}

impl IntakeError {
    pub fn field(&self) -> Option<&str> {
        match self {
            IntakeError::Spec(e) => Some(&e.field),
            IntakeError::Image(e) => e.field(),
            IntakeError::UnknownField { field, .. }
            | IntakeError::DuplicateField { field }
            | IntakeError::MissingField { field, .. } => Some(field),
        }
    }
}

/// The error for an upload field the API does not know.
pub fn unknown_field(name: &str) -> IntakeError {
    IntakeError::UnknownField {
        field: name.to_string(),
        message: "unknown upload field; use spec, albedo, normal, roughness, specular, target (or target0, target1, ...), \
                  material_mask, target_mask (or target_mask0, ...)"
            .into(),
    }
}

/// Check a whole submission. CPU-heavy (every image is decoded once): call it off the async
/// runtime. Images are decoded one at a time and dropped, so peak memory is one image.
pub fn validate(
    spec_json: Option<&[u8]>,
    uploads: Vec<Upload>,
    defaults: &Defaults,
    limits: &DecodeLimits,
) -> Result<ValidatedJob, IntakeError> {
    validate_within(spec_json, uploads, defaults, limits, u64::MAX)
}

/// `validate`, refusing a submission whose images would decode to more than
/// `max_decoded_bytes` together (from their headers, before any is decoded): many images
/// just under the per-image limit must not cost the sum of them.
pub fn validate_within(
    spec_json: Option<&[u8]>,
    uploads: Vec<Upload>,
    defaults: &Defaults,
    limits: &DecodeLimits,
    max_decoded_bytes: u64,
) -> Result<ValidatedJob, IntakeError> {
    let mut by_kind: BTreeMap<InputKind, Upload> = BTreeMap::new();
    let mut map_sizes = BTreeMap::new();
    let mut decoded: u64 = 0;
    for up in uploads {
        let kind = InputKind::from_field(&up.field).ok_or_else(|| unknown_field(&up.field))?;
        if by_kind.contains_key(&kind) {
            return Err(IntakeError::DuplicateField {
                field: kind.canonical(),
            });
        }
        let (width, height, bytes) = material::declared_bytes(&up.bytes, &up.field, limits)?;
        decoded = decoded.saturating_add(bytes);
        if decoded > max_decoded_bytes {
            return Err(IntakeError::Image(MaterialError::TooLarge {
                field: up.field.clone(),
                width,
                height,
                limit: format!(
                    "the images of one job may decode to {max_decoded_bytes} bytes together (server flag --max-decoded-bytes); this one brings them to {decoded}"
                ),
            }));
        }
        if let InputKind::Map(name) = kind {
            map_sizes.insert(name.to_string(), (width as u32, height as u32));
        }
        by_kind.insert(kind, up);
    }

    // Targets must be numbered 0..n without gaps, so "target 1" always means the same photo.
    let target_ids: Vec<u32> = by_kind
        .keys()
        .filter_map(|k| {
            if let InputKind::Target(i) = k {
                Some(*i)
            } else {
                None
            }
        })
        .collect();
    if target_ids.is_empty() {
        return Err(IntakeError::MissingField {
            field: "target".into(),
            message:
                "at least one target photo is required (`target`, or `target0`, `target1`, ...)"
                    .into(),
        });
    }
    let num_targets = target_ids.len() as u32;
    for (expected, &got) in target_ids.iter().enumerate() {
        if got != expected as u32 {
            return Err(IntakeError::MissingField {
                field: format!("target{expected}"),
                message: format!("target{got} was uploaded, so target{expected} is needed too (targets are numbered from 0 without gaps)"),
            });
        }
    }

    let mut summary = InputSummary {
        num_targets,
        map_sizes,
        ..Default::default()
    };
    for (kind, up) in &by_kind {
        let field = up.field.as_str();
        let sampling = match kind {
            InputKind::MaterialMask | InputKind::TargetMask(_) => Sampling::Nearest,
            _ => Sampling::Area,
        };
        let img = material::decode_as(&up.bytes, field, limits, sampling)?;
        match kind {
            InputKind::Map("normal") => material::validate_inputs(&MapInputs {
                normal: Some(&img),
                ..Default::default()
            })?,
            InputKind::MaterialMask => {
                summary.material_labels = Some(LabelMap::from_image(&img).distinct_labels())
            }
            InputKind::TargetMask(i) => {
                if *i >= num_targets {
                    return Err(IntakeError::UnknownField {
                        field: field.to_string(),
                        message: format!(
                            "a mask for target {i}, but only {num_targets} target(s) were uploaded"
                        ),
                    });
                }
                summary
                    .target_labels
                    .insert(*i, LabelMap::from_image(&img).distinct_labels());
            }
            _ => {}
        }
    }

    let parsed = spec::parse(spec_json.unwrap_or(b""))?;
    // Below 2^53 so the seed survives any JSON client (JavaScript numbers are doubles).
    let spec = spec::resolve(&parsed, defaults, &summary, || rand::random::<u64>() >> 11)?;
    let inputs = by_kind
        .into_iter()
        .map(|(k, up)| (k.canonical(), up.bytes))
        .collect();
    Ok(ValidatedJob { spec, inputs })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_names() {
        assert_eq!(InputKind::from_field("target"), Some(InputKind::Target(0)));
        assert_eq!(InputKind::from_field("target3"), Some(InputKind::Target(3)));
        assert_eq!(
            InputKind::from_field("target_mask"),
            Some(InputKind::TargetMask(0))
        );
        assert_eq!(
            InputKind::from_field("target_mask12"),
            Some(InputKind::TargetMask(12))
        );
        assert_eq!(
            InputKind::from_field("mat_mask"),
            Some(InputKind::MaterialMask)
        );
        for bad in [
            "target01", "target-1", "target16", "targets", "Albedo", "spec", "",
        ] {
            assert_eq!(InputKind::from_field(bad), None, "{bad}");
        }
    }
}
