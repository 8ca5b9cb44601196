//! The `quality` section of `report.json`: the job's own result measured against its photos and
//! its input as `python -m mattransfer.evaluation.quality` measures a case
//! (`material::quality`), so that a backend can flag a weak result without looking at it.

use std::time::Instant;

use ndarray::Array4;
use serde_json::{json, Value};

use super::prepare::Prepared;
use crate::job::RunError;
use crate::material::quality;
use crate::material::{self, Edge};

/// Scores of `maps` (the output, `[1, 9, R, R]`) and of `input` (the uploaded maps at the same
/// side) and of the colour-match baseline against the job's photos, at the output's side; the
/// texture at the photos' own side where they are smaller (a photo shows nothing finer).
pub(super) fn measure(
    prepared: &Prepared,
    maps: &Array4<f32>,
    input: &Array4<f32>,
) -> Result<Value, RunError> {
    let t0 = Instant::now();
    let res = maps.dim().3;
    let targets = &prepared.inputs.targets;
    let tex_res = targets
        .iter()
        .map(|t| t.width.min(t.height) as usize)
        .chain([res])
        .min()
        .unwrap_or(res);
    let light = prepared.light.cpu();
    let photos: Vec<Array4<f32>> = targets
        .iter()
        .map(|t| material::image_tensor(t, res))
        .collect();
    let regions = prepared.rule_regions(res)?;
    let matched = quality::colour_match(input, &photos, &regions);
    // At the output's side already unless a photo is smaller: read and resize them once then.
    let (tex_photos, tex_regions) = if tex_res == res {
        (photos, regions.clone())
    } else {
        let p: Vec<Array4<f32>> = targets
            .iter()
            .map(|t| material::image_tensor(t, tex_res))
            .collect();
        (p, prepared.rule_regions(tex_res)?)
    };
    let texture = |m: &Array4<f32>| {
        let img = material::render::render(m, &light);
        let img = if tex_res == res {
            img
        } else {
            resize(&img, tex_res)
        };
        let d: Vec<f64> = tex_regions
            .iter()
            .enumerate()
            .map(|(i, r)| {
                quality::texture_distance(
                    &img,
                    &tex_photos[r.target],
                    &r.material,
                    &r.photo,
                    i as u64,
                )
            })
            .collect();
        d.iter().sum::<f64>() / d.len().max(1) as f64
    };
    let structure = quality::structure(input, maps);
    let mut structure_json = serde_json::Map::new();
    for (name, r) in &structure.channels {
        structure_json.insert(name.clone(), json!(r));
    }
    structure_json.insert("mean".into(), json!(structure.mean));
    structure_json.insert("no_layout".into(), json!(structure.no_layout));
    let seams = |m: &Array4<f32>| {
        let parts = [0..3, 3..5, 5..6].map(|r| m.slice(ndarray::s![.., r, .., ..]).to_owned());
        let z = parts.iter().map(material::seam_z).fold(f32::MIN, f32::max);
        let excess = parts
            .iter()
            .map(material::seam_excess)
            .fold(f32::MIN, f32::max);
        (z, excess)
    };
    let (seam_out, seam_in) = (seams(maps), seams(input));
    Ok(json!({
        "resolution": res,
        "texture_resolution": tex_res,
        "rules": regions.len(),
        "texture": {
            "input": texture(input),
            "colour_match": texture(&matched),
            "output": texture(maps),
        },
        "structure": structure_json,
        "seam_z": {"output": seam_out.0, "input": seam_in.0},
        "seam_excess": {"output": seam_out.1, "input": seam_in.1},
        "seconds": t0.elapsed().as_secs_f64(),
    }))
}

/// An sRGB rendering `[1, 3, R, R]` at another side (Lanczos, edges clamped, as photos are read).
fn resize(img: &Array4<f32>, side: usize) -> Array4<f32> {
    let (h, w) = (img.dim().2, img.dim().3);
    let mut out = Array4::<f32>::zeros((1, 3, side, side));
    for c in 0..3 {
        let plane: Vec<f32> = img
            .slice(ndarray::s![0, c, .., ..])
            .iter()
            .copied()
            .collect();
        let small = material::convert::resize_plane(&plane, w, h, side, side, Edge::Clamp);
        for (i, v) in small.into_iter().enumerate() {
            out[[0, c, i / side, i % side]] = v.clamp(0.0, 1.0);
        }
    }
    out
}
