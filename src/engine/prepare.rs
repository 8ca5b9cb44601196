//! A job's inputs as the optimisation sees them: the input maps made periodic where they do not
//! tile, each photo relit with the renderer's falloff, the per-pixel start colour-matched to the
//! photos, and the style targets: the photos' features and each rule's regions.

use anyhow::Context;
use ndarray::Array4;

use super::graphs::{view4, Graphs};
use super::inputs::{JobInputs, MapImages};
use super::light::LightInputs;
use super::style::{RuleRegions, SlotFeatures, StyleProblem};
use crate::job::{Fault, ResolvedSpec, RunError};
use crate::material::quality::Region;
use crate::material::{self, erosion_kernel, LabelMap};
use crate::runtime::SlotInfo;

/// Seam z from which a map counts as not tileable (an ordinary pixel boundary stays below it).
const SEAM_Z_TILES: f32 = 3.0;

/// Channels of albedo, normal, roughness and specular in a maps tensor.
const MAP_CHANNELS: [(usize, usize); 4] = [(0, 3), (3, 5), (5, 6), (6, 9)];

pub struct Prepared<'a> {
    spec: &'a ResolvedSpec,
    pub inputs: JobInputs,
    /// Which maps are made periodic before optimising (`non_tiling_maps`).
    periodic: [bool; 4],
    pub light: LightInputs,
}

/// With `prepare.tileable`: which maps do not tile: a seam z of 3 or more, and a wrap-around step
/// larger than every step inside the map (`seam_excess` above 1). A map that tiles is left as it
/// is: its periodic component turns the wrap's mean jump into a ramp across the whole map, for a
/// normal map a tilt of the whole surface (a grout line cut in half along the border tilted the
/// edges of a tile sample by 0.38 in n_x). Judged once, at the job's working resolution, so the
/// 64 px stage and the refinement treat the same maps the same way.
fn non_tiling_maps(inputs: &JobInputs, spec: &ResolvedSpec, res: usize) -> [bool; 4] {
    if !spec.prepare.tileable {
        return [false; 4];
    }
    let judge_res = spec.refine.map_or(res, |r| r.resolution as usize);
    non_tiling(&inputs.maps(judge_res, spec.normals.input))
}

/// Which of the four maps in `maps` do not tile (see `non_tiling_maps`).
fn non_tiling(maps: &Array4<f32>) -> [bool; 4] {
    MAP_CHANNELS.map(|(lo, hi)| {
        let map = maps.slice(ndarray::s![.., lo..hi, .., ..]).to_owned();
        material::seam_z(&map) >= SEAM_Z_TILES && material::seam_excess(&map) > 1.0
    })
}

/// `maps` with each map flagged in `periodic` replaced by its periodic component.
fn periodic_where(mut maps: Array4<f32>, periodic: [bool; 4]) -> Array4<f32> {
    if periodic.iter().any(|&p| p) {
        for (&(lo, hi), _) in MAP_CHANNELS.iter().zip(periodic).filter(|(_, p)| *p) {
            let part = maps.slice(ndarray::s![.., lo..hi, .., ..]).to_owned();
            let periodic = material::periodic_component(&part).mapv(|v| v.clamp(-1.0, 1.0));
            maps.slice_mut(ndarray::s![.., lo..hi, .., ..])
                .assign(&periodic);
        }
        material::renormalize_normals(&mut maps);
    }
    maps
}

impl<'a> Prepared<'a> {
    /// `res`: the generator resolution.
    pub fn new(inputs: JobInputs, spec: &'a ResolvedSpec, res: usize) -> Prepared<'a> {
        Prepared {
            periodic: non_tiling_maps(&inputs, spec, res),
            light: LightInputs::from_spec(&spec.light),
            spec,
            inputs,
        }
    }

    /// The input maps at `res` as uploaded, for the report and the input rendering.
    pub fn input_maps(&self, res: usize) -> Array4<f32> {
        self.inputs.maps(res, self.spec.normals.input)
    }

    /// The input maps at `res`, each map in `self.periodic` replaced by its periodic component
    /// (see `non_tiling_maps`), so the result tiles even when the input does not.
    pub fn maps(&self, res: usize) -> Array4<f32> {
        self.prepare_maps(self.input_maps(res))
    }

    /// `input_maps` of other images of the same maps (the full-size ones).
    pub fn input_maps_of(&self, images: &MapImages, res: usize) -> Array4<f32> {
        images.tensor(res, self.spec.normals.input)
    }

    /// `maps` for input maps read again at another size (`input_maps_of`, the full-size ones
    /// for the output), their tiling judged again at that size: a seam too fine for the working
    /// resolution to see would come back with the input's detail.
    pub fn prepare_again(&self, maps: Array4<f32>) -> Array4<f32> {
        let mut periodic = self.periodic;
        if self.spec.prepare.tileable {
            for (p, fine) in periodic.iter_mut().zip(non_tiling(&maps)) {
                *p |= fine;
            }
        }
        periodic_where(maps, periodic)
    }

    fn prepare_maps(&self, maps: Array4<f32>) -> Array4<f32> {
        periodic_where(maps, self.periodic)
    }

    /// Target photo `t` at `res` as the style loss sees it: with `even_lighting`, its own
    /// large-scale lighting replaced by the falloff the renderer gives a uniform material.
    pub fn target_image(
        &self,
        graphs: &mut Graphs,
        t: usize,
        res: usize,
    ) -> anyhow::Result<Array4<f32>> {
        let img = material::image_tensor(&self.inputs.targets[t], res);
        if !self.spec.prepare.even_lighting {
            return Ok(img);
        }
        // A uniform material with the input's mean albedo, roughness and specular, flat normal.
        let maps = self.maps(res);
        let mut flat = Array4::<f32>::zeros((1, 9, res, res));
        for c in [0, 1, 2, 5, 6, 7, 8] {
            let mean = maps.slice(ndarray::s![0, c, .., ..]).mean().unwrap_or(0.0);
            flat.slice_mut(ndarray::s![0, c, .., ..]).fill(mean);
        }
        let flat_render = graphs.render(&flat, &self.light)?;
        Ok(material::relight_photo(&img, &flat_render))
    }

    /// Where a per-pixel stage starts and what it is held to: the prepared input, with its albedo
    /// moved to each rule's target colours when the spec asks (`match_colour`).
    pub fn pixel_start(
        &self,
        graphs: &mut Graphs,
        maps: &Array4<f32>,
    ) -> Result<Array4<f32>, RunError> {
        let mut out = maps.clone();
        if !self.spec.prepare.match_colour {
            return Ok(out);
        }
        let res = maps.dim().3;
        let pixels = |img: &Array4<f32>, region: &[bool]| -> Vec<[f32; 3]> {
            (0..res * res)
                .filter(|&i| region[i])
                .map(|i| [0, 1, 2].map(|c| img[[0, c, i / res, i % res]]))
                .collect()
        };
        if self.spec.rules.is_empty() {
            let photo = self.target_image(graphs, 0, res)?;
            let all = vec![true; res * res];
            let to = material::lab_stats(pixels(&photo, &all).into_iter());
            material::match_albedo(&mut out, &all, to);
            let rendered = graphs.render(&out, &self.light)?;
            let seen = material::lab_stats(pixels(&rendered, &all).into_iter());
            material::match_albedo(&mut out, &all, material::correct_for_shading(to, seen));
            return Ok(out);
        }
        let mat = self.material_mask()?;
        let mut matches = Vec::new();
        for rule in &self.spec.rules {
            let t = rule.target as usize;
            let tmask = self.target_mask(t)?;
            let target_region = tmask
                .resize_nearest(res as u32, res as u32)
                .erode(rule.target_label, 1);
            let material_region = mat
                .resize_nearest(res as u32, res as u32)
                .erode(rule.material_label, 1);
            if target_region.iter().any(|&b| b) && material_region.iter().any(|&b| b) {
                let photo = self.target_image(graphs, t, res)?;
                let to = material::lab_stats(pixels(&photo, &target_region).into_iter());
                matches.push((material_region, to));
            }
        }
        for (region, to) in &matches {
            material::match_albedo(&mut out, region, *to);
        }
        // The photo shows albedo times shading: correct each region by how its rendering
        // under the job's light misses the photo's colours.
        let rendered = graphs.render(&out, &self.light)?;
        for (region, to) in &matches {
            let seen = material::lab_stats(pixels(&rendered, region).into_iter());
            material::match_albedo(&mut out, region, material::correct_for_shading(*to, seen));
        }
        Ok(out)
    }

    /// The job's rules as regions at `res` (labels nearest-resized, not eroded; the whole
    /// material and the first photo without rules), for the measures.
    pub fn rule_regions(&self, res: usize) -> Result<Vec<Region>, RunError> {
        if self.spec.rules.is_empty() {
            let all = vec![true; res * res];
            return Ok(vec![Region {
                material: all.clone(),
                target: 0,
                photo: all,
            }]);
        }
        let mat = self.material_mask()?.resize_nearest(res as u32, res as u32);
        let mut out = Vec::new();
        for rule in &self.spec.rules {
            let t = rule.target as usize;
            let photo = self
                .target_mask(t)?
                .resize_nearest(res as u32, res as u32)
                .erode(rule.target_label, 1);
            out.push(Region {
                material: mat.erode(rule.material_label, 1),
                target: t,
                photo,
            });
        }
        Ok(out)
    }

    /// The material's label map, which rules need (intake checks it is there).
    fn material_mask(&self) -> Result<&LabelMap, RunError> {
        self.inputs
            .material_mask
            .as_ref()
            .context("rules need a material_mask")
            .input_fault()
    }

    fn target_mask(&self, t: usize) -> Result<&LabelMap, RunError> {
        self.inputs
            .target_masks
            .get(&t)
            .with_context(|| format!("rule needs target_mask{t}"))
            .input_fault()
    }

    /// The style side at `res`: every photo's features at `slots`, and each rule's eroded
    /// regions at every slot.
    pub fn style_problem(
        &self,
        graphs: &mut Graphs,
        res: usize,
        slots: &[SlotInfo],
    ) -> Result<StyleProblem, RunError> {
        let mut targets = Vec::new();
        for t in 0..self.inputs.targets.len() {
            let img = self.target_image(graphs, t, res)?;
            let mut out =
                graphs.forward(&format!("style_features_{res}"), &[("image", view4(&img))])?;
            targets.push(SlotFeatures::from_outputs(&mut out, slots)?);
        }
        let kernel = erosion_kernel(res);
        let mut rules = Vec::new();
        if self.spec.rules.is_empty() {
            rules.push(RuleRegions::whole(0, slots));
        } else {
            let mat = self.material_mask()?;
            for rule in &self.spec.rules {
                let t = rule.target as usize;
                let tmask = self.target_mask(t)?;
                let regions = slots
                    .iter()
                    .map(|s| {
                        let m = mat.region_indices(
                            rule.material_label,
                            s.width as u32,
                            s.height as u32,
                            kernel,
                        );
                        let g = tmask.region_indices(
                            rule.target_label,
                            s.width as u32,
                            s.height as u32,
                            kernel,
                        );
                        (!m.is_empty() && !g.is_empty()).then_some((m, g))
                    })
                    .collect();
                rules.push(RuleRegions { target: t, regions });
            }
        }
        Ok(StyleProblem {
            slots: slots.to_vec(),
            targets,
            rules,
            graph_rules: 1,
            sort_targets: false,
        })
    }
}
