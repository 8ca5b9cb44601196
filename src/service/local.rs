//! A local job (`material-transfer run`): a folder in the research layout turned into the same
//! uploads and spec a `POST /jobs` carries, validated the same way, with its work files in the
//! output folder so that running the same command again resumes.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::{Map, Value};

use super::intake::{self, Upload, MAP_FIELDS};
use crate::job::{Defaults, JobContext, ResolvedSpec};
use crate::material::DecodeLimits;

const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "bmp", "exr", "tga"];

/// A folder in the research layout: albedo, normal, roughness, specular (any supported
/// extension), target*.{jpg,png}, mat_mask.png, target_mask*.png and config.json.
pub struct Folder<'a> {
    pub material: &'a Path,
    /// Target photos in order; empty: the folder's own target* files.
    pub targets: &'a [PathBuf],
    /// The job spec (the `spec` part of `POST /jobs`): a JSON object, or the path of a file
    /// holding one.
    pub spec: Option<&'a str>,
}

/// Files in `dir` whose stem (lower-cased) satisfies `want`, with an image extension, sorted.
fn images_where(dir: &Path, want: impl Fn(&str) -> bool) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let (Some(stem), Some(ext)) = (path.file_stem(), path.extension()) else {
            continue;
        };
        let (stem, ext) = (
            stem.to_string_lossy().to_ascii_lowercase(),
            ext.to_string_lossy().to_ascii_lowercase(),
        );
        if IMAGE_EXTENSIONS.contains(&ext.as_str()) && want(&stem) {
            out.push((stem, path));
        }
    }
    out.sort();
    Ok(out)
}

fn read(field: &str, path: &Path) -> anyhow::Result<Upload> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Upload {
        field: field.to_string(),
        bytes: bytes.into(),
    })
}

/// The uploads and the spec JSON a folder in the research layout amounts to.
pub fn collect_folder(folder: &Folder) -> anyhow::Result<(Vec<Upload>, Vec<u8>)> {
    let dir = folder.material;
    let mut uploads = Vec::new();
    for map in MAP_FIELDS {
        let found = images_where(dir, |s| s == map)?;
        if found.len() > 1 {
            anyhow::bail!(
                "{} has more than one {map} file: {:?}",
                dir.display(),
                found.iter().map(|f| &f.1).collect::<Vec<_>>()
            );
        }
        if let Some((_, path)) = found.first() {
            uploads.push(read(map, path)?);
        }
    }
    let targets: Vec<PathBuf> = if folder.targets.is_empty() {
        // target.jpg, or target0.jpg, target1.jpg, ... in index order.
        let mut found = images_where(dir, |s| {
            s == "target"
                || s.strip_prefix("target")
                    .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        })?;
        found.sort_by_key(|(stem, _)| {
            stem.trim_start_matches("target")
                .parse::<u32>()
                .unwrap_or(0)
        });
        found.into_iter().map(|(_, p)| p).collect()
    } else {
        folder.targets.to_vec()
    };
    if targets.is_empty() {
        anyhow::bail!(
            "no target photo: pass --target FILE or put target.jpg (or target0.jpg, ...) in {}",
            dir.display()
        );
    }
    for (i, t) in targets.iter().enumerate() {
        uploads.push(read(&format!("target{i}"), t)?);
    }
    for (_, path) in images_where(dir, |s| s == "mat_mask" || s == "material_mask")? {
        uploads.push(read("material_mask", &path)?);
    }
    for (stem, path) in images_where(dir, |s| s.starts_with("target_mask"))? {
        uploads.push(read(&stem, &path)?);
    }

    let mut spec: Map<String, Value> = match folder.spec {
        Some(arg) => {
            let (text, what) = if arg.trim_start().starts_with('{') {
                (arg.as_bytes().to_vec(), "--spec".to_string())
            } else {
                let text = std::fs::read(arg).with_context(|| format!("reading {arg}"))?;
                (text, arg.to_string())
            };
            match serde_json::from_slice(&text).with_context(|| format!("{what} is not JSON"))? {
                Value::Object(m) => m,
                _ => anyhow::bail!("{what} must hold a JSON object"),
            }
        }
        None => Map::new(),
    };
    // The research config.json carries the rules; a spec that names its own rules wins.
    let config = dir.join("config.json");
    if config.is_file() && !spec.contains_key("rules") && !spec.contains_key("labels") {
        let text =
            std::fs::read(&config).with_context(|| format!("reading {}", config.display()))?;
        let cfg: Value = serde_json::from_slice(&text)
            .with_context(|| format!("{} is not JSON", config.display()))?;
        if let Some(labels) = cfg.get("labels") {
            spec.insert("labels".into(), labels.clone());
        }
        if let (Some(n), false) = (cfg.get("num_targets"), spec.contains_key("num_targets")) {
            spec.insert("num_targets".into(), n.clone());
        }
    }
    Ok((uploads, serde_json::to_vec(&Value::Object(spec))?))
}

/// A validated local job whose inputs are written under `<out>/.job`, ready for a runner.
pub struct LocalJob {
    pub ctx: JobContext,
    work: PathBuf,
}

impl LocalJob {
    /// Validates the folder's job as the service would and writes its inputs. The same job
    /// again (same spec, and no explicit seed) keeps its seed and its checkpoint, so it resumes.
    pub fn prepare(
        folder: &Folder,
        out: &Path,
        defaults: &Defaults,
        limits: &DecodeLimits,
    ) -> anyhow::Result<LocalJob> {
        let (uploads, spec_json) = collect_folder(folder)?;
        let mut job = intake::validate(Some(&spec_json), uploads, defaults, limits)?;
        let work = out.join(".job");
        let (input_dir, checkpoint) = (work.join("inputs"), work.join("checkpoint.bin"));
        let spec_file = work.join("spec.json");
        let previous: Option<ResolvedSpec> = std::fs::read(&spec_file)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let explicit_seed = serde_json::from_slice::<Value>(&spec_json)
            .ok()
            .and_then(|v| v.get("seed").cloned())
            .is_some();
        if let (Some(prev), false) = (&previous, explicit_seed) {
            job.spec.seed = prev.seed; // same job again: keep its seed so the checkpoint still fits
        }
        if previous.as_ref() != Some(&job.spec) {
            let _ = std::fs::remove_file(&checkpoint);
        }
        std::fs::create_dir_all(&input_dir)
            .with_context(|| format!("creating {}", input_dir.display()))?;
        for (name, bytes) in &job.inputs {
            std::fs::write(input_dir.join(name), bytes)?;
        }
        std::fs::write(&spec_file, serde_json::to_vec_pretty(&job.spec)?)?;
        Ok(LocalJob {
            ctx: JobContext {
                id: "local".into(),
                spec: job.spec,
                input_dir,
                output_dir: out.to_path_buf(),
                checkpoint_path: checkpoint,
            },
            work,
        })
    }

    /// After success: the work files are no longer needed.
    pub fn finish(self) {
        let _ = std::fs::remove_dir_all(&self.work);
    }
}
