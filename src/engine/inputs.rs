//! A job's uploaded inputs, decoded from the job's input folder at the size the engine works at
//! (`DecodeLimits::working_side`); the maps also at the output's size, for the last step.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use ndarray::Array4;

use crate::job::{Fault, RunError};
use crate::material::{
    self, DecodeLimits, LabelMap, MapInputs, NormalConvention, RawImage, Sampling,
};

/// The uploaded material maps, each optional.
pub struct MapImages {
    pub albedo: Option<RawImage>,
    pub normal: Option<RawImage>,
    pub roughness: Option<RawImage>,
    pub specular: Option<RawImage>,
}

impl MapImages {
    /// The maps in `dir`, each reduced while decoding for `limits.working_side`.
    pub fn load(dir: &Path, limits: &DecodeLimits) -> Result<MapImages, RunError> {
        Ok(MapImages {
            albedo: read(dir, "albedo", limits)?,
            normal: read(dir, "normal", limits)?,
            roughness: read(dir, "roughness", limits)?,
            specular: read(dir, "specular", limits)?,
        })
    }

    /// The maps tensor at `res` x `res`.
    pub fn tensor(&self, res: usize, convention: NormalConvention) -> Array4<f32> {
        let inputs = MapInputs {
            albedo: self.albedo.as_ref(),
            normal: self.normal.as_ref(),
            roughness: self.roughness.as_ref(),
            specular: self.specular.as_ref(),
        };
        material::maps_tensor(&inputs, res, convention)
    }
}

pub struct JobInputs {
    /// The maps at the working side: a full-size map is read again for the output
    /// (`MapImages::load` with the output's side) only when the result is carried to it.
    pub maps: MapImages,
    pub targets: Vec<RawImage>,
    pub material_mask: Option<LabelMap>,
    pub target_masks: BTreeMap<usize, LabelMap>,
}

/// An input reduced to the working side while decoding: a worker holds every input of a job at
/// once, so full-size photos would cost the sum of their full sizes in f32. A file that cannot
/// be read is a storage fault; one that does not decode is the input's (intake decoded it with
/// other limits, or it was stored by another version).
fn read_as(
    dir: &Path,
    name: &str,
    limits: &DecodeLimits,
    sampling: Sampling,
) -> Result<Option<RawImage>, RunError> {
    let path = dir.join(name);
    if !path.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&path)
        .with_context(|| format!("reading the input {name}"))
        .storage_fault()?;
    Ok(Some(
        material::decode_as(&bytes, name, limits, sampling).input_fault()?,
    ))
}

fn read(dir: &Path, name: &str, limits: &DecodeLimits) -> Result<Option<RawImage>, RunError> {
    read_as(dir, name, limits, Sampling::Area)
}

/// Label masks keep one pixel of each block: a mean would invent labels.
fn read_mask(dir: &Path, name: &str, limits: &DecodeLimits) -> Result<Option<LabelMap>, RunError> {
    Ok(read_as(dir, name, limits, Sampling::Nearest)?.map(|m| LabelMap::from_image(&m)))
}

impl JobInputs {
    pub fn load(
        dir: &Path,
        num_targets: usize,
        limits: &DecodeLimits,
    ) -> Result<JobInputs, RunError> {
        let mut targets = Vec::new();
        let mut target_masks = BTreeMap::new();
        for i in 0..num_targets.max(1) {
            let t = read(dir, &format!("target{i}"), limits)?
                .with_context(|| format!("input target{i} is missing"))
                .storage_fault()?;
            targets.push(t);
            if let Some(m) = read_mask(dir, &format!("target_mask{i}"), limits)? {
                target_masks.insert(i, m);
            }
        }
        Ok(JobInputs {
            maps: MapImages::load(dir, limits)?,
            targets,
            material_mask: read_mask(dir, "material_mask", limits)?,
            target_masks,
        })
    }

    /// The input maps at `res` x `res`.
    pub fn maps(&self, res: usize, convention: NormalConvention) -> Array4<f32> {
        self.maps.tensor(res, convention)
    }
}
