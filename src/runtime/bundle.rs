//! A model bundle on disk: `manifest.json` (the contract), the ONNX graphs and `weights.bin`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Deserialize;

/// The manifest format this engine is written against.
/// 2: the per-pixel graphs take a `shift` input (the origin of the view their style loss renders).
pub const FORMAT_VERSION: u32 = 2;

#[derive(Debug, Clone, Deserialize)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<i64>,
    #[serde(default = "default_dtype")]
    pub dtype: String,
}

fn default_dtype() -> String {
    "float32".into()
}

#[derive(Debug, Clone, Deserialize)]
pub struct GraphInfo {
    pub file: String,
    pub kind: String,
    pub resolution: usize,
    pub inputs: Vec<TensorInfo>,
    pub outputs: Vec<TensorInfo>,
    /// Inputs whose gradients (`grad_<name>`) are outputs.
    #[serde(default)]
    pub variables: Vec<String>,
    pub loss: Option<String>,
    pub max_rules: Option<usize>,
}

/// One style slot: a VGG layer at one scale of the rendering.
#[derive(Debug, Clone, Deserialize)]
pub struct SlotInfo {
    pub index: usize,
    pub scale: usize,
    pub layer: String,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub samples: usize,
}

#[derive(Debug, Clone, Deserialize)]
pub struct LatentInfo {
    pub w_plus: TensorInfo,
    pub noise: Vec<TensorInfo>,
    pub init: LatentInit,
}

#[derive(Debug, Clone, Deserialize)]
pub struct LatentInit {
    pub file: String,
}

/// The typed part of the manifest the engine needs; the whole document stays available as JSON.
#[derive(Debug, Clone, Deserialize)]
pub struct ManifestInfo {
    pub format_version: u32,
    pub name: String,
    pub resolution: usize,
    /// The default refinement resolution.
    pub refine_resolution: usize,
    /// Every resolution the bundle has refine graphs for, the default first (absent in bundles
    /// that refine at one resolution only).
    #[serde(default)]
    pub refine_resolutions: Vec<usize>,
    pub latent: LatentInfo,
    pub style_slots: Vec<SlotInfo>,
    pub refine_style_slots: Vec<SlotInfo>,
    #[serde(default)]
    pub refine_style_slots_by_resolution: BTreeMap<String, Vec<SlotInfo>>,
    pub sampling: SamplingInfo,
    pub graphs: BTreeMap<String, GraphInfo>,
}

/// How the caller draws a step's randomness.
#[derive(Debug, Clone, Deserialize)]
pub struct SamplingInfo {
    /// Per-pixel steps shift their style view by multiples of this (the coarsest slot's cell).
    pub pixel_shift_multiple: usize,
}

#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: serde_json::Value,
    pub info: ManifestInfo,
}

impl Bundle {
    pub fn load(dir: &Path) -> anyhow::Result<Bundle> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading the bundle manifest {} (build bundles with `make bundles`)",
                path.display()
            )
        })?;
        let manifest: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let info: ManifestInfo = serde_json::from_value(manifest.clone())
            .with_context(|| format!("{} does not follow the manifest format", path.display()))?;
        if info.format_version != FORMAT_VERSION {
            bail!(
                "bundle {} has manifest format {}, this build reads format {FORMAT_VERSION}",
                dir.display(),
                info.format_version
            );
        }
        for (name, g) in &info.graphs {
            if !dir.join(&g.file).is_file() {
                bail!(
                    "bundle {}: graph {name} lists {}, which is missing",
                    dir.display(),
                    g.file
                );
            }
        }
        Ok(Bundle {
            dir: dir.to_path_buf(),
            manifest,
            info,
        })
    }

    pub fn graph(&self, name: &str) -> anyhow::Result<&GraphInfo> {
        self.info
            .graphs
            .get(name)
            .with_context(|| format!("bundle {} has no graph `{name}`", self.info.name))
    }

    /// The initial W+ (mean W repeated), row-major `[1, L, S]`.
    pub fn latent_init(&self) -> anyhow::Result<Vec<f32>> {
        let path = self.dir.join(&self.info.latent.init.file);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let want: i64 = self.info.latent.w_plus.shape.iter().product();
        if bytes.len() != want as usize * 4 {
            bail!(
                "{} holds {} bytes, expected {} floats",
                path.display(),
                bytes.len(),
                want
            );
        }
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// The gradient graph of `kind` (transfer, pixel, refine) at `resolution` for `loss` to use
    /// for `rules` rules: the smallest that takes them.
    pub fn rule_variant(
        &self,
        kind: &str,
        resolution: usize,
        loss: &str,
        rules: usize,
    ) -> anyhow::Result<String> {
        self.info
            .graphs
            .iter()
            .filter(|(_, g)| {
                g.kind == kind && g.resolution == resolution && g.loss.as_deref() == Some(loss)
            })
            .filter_map(|(n, g)| g.max_rules.filter(|&m| m >= rules).map(|m| (m, n.clone())))
            .min()
            .map(|(_, n)| n)
            .with_context(|| {
                format!(
                    "bundle {} has no {kind} graph at {resolution} px for loss {loss} with {rules} rules",
                    self.info.name
                )
            })
    }

    /// The resolutions the bundle refines at, the default first.
    pub fn refine_resolutions(&self) -> Vec<usize> {
        if self.info.refine_resolutions.is_empty() {
            vec![self.info.refine_resolution]
        } else {
            self.info.refine_resolutions.clone()
        }
    }

    /// The style slots of a refinement at `resolution`, if the bundle refines there.
    pub fn refine_style_slots(&self, resolution: usize) -> Option<Vec<SlotInfo>> {
        if resolution == self.info.refine_resolution {
            return Some(self.info.refine_style_slots.clone());
        }
        self.info
            .refine_style_slots_by_resolution
            .get(&resolution.to_string())
            .cloned()
    }
}
