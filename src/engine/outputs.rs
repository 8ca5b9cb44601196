//! Writing a finished job's results: maps in every requested format, renderings of input and
//! output, a 2x2 tiled rendering, and the numbers for the report.

use std::path::Path;

use ndarray::Array4;

use super::graphs::Graphs;
use super::light::LightInputs;
use crate::job::spec::{Animation, AnimationFormat};
use crate::job::{ResolvedSpec, ResultFile, RunError};
use crate::material::{self, MapFormat};

pub struct Outputs<'a> {
    pub dir: &'a Path,
    /// The maps returned, at the output resolution.
    pub maps: &'a Array4<f32>,
    /// The input maps as uploaded, at the output resolution.
    pub input_maps: &'a Array4<f32>,
    /// The result and the input at the working resolution, which the renderings show (the
    /// render graphs are built for it).
    pub working_maps: &'a Array4<f32>,
    pub working_input: &'a Array4<f32>,
    pub spec: &'a ResolvedSpec,
    pub light: &'a LightInputs,
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), RunError> {
    let path = dir.join(name);
    let tmp = path.with_extension("part");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, &path)?;
    Ok(())
}

/// A light that shades every pixel alike (directional, camera far away), so the rendering of a
/// tileable material tiles too and a 2x2 tiling shows only the material's own seams.
fn seam_light() -> LightInputs {
    LightInputs {
        pos: [0.3, 0.4, 1.0],
        cam: [0.0, 0.0, 1.0e4],
        power: [2.5; 3],
        size: [1.0],
        kind: [1.0],
    }
}

pub fn write_all(
    eng: &mut Graphs,
    o: &Outputs,
) -> Result<(Vec<ResultFile>, serde_json::Value), RunError> {
    let mut files = Vec::new();
    for &format in &o.spec.formats {
        let encoded = material::encode_maps(o.maps, o.spec.normals.output, format)
            .map_err(anyhow::Error::from)?;
        for (name, bytes) in encoded {
            write(o.dir, &name, &bytes)?;
            files.push(ResultFile {
                name,
                media_type: format.content_type().into(),
                kind: "map".into(),
            });
        }
    }
    let render_out = eng.render(o.working_maps, o.light)?;
    let render_in = eng.render(o.working_input, o.light)?;
    let flat = eng.render(o.working_maps, &seam_light())?;
    let tiled = material::tile2x2(&flat);
    for (name, img) in [
        ("render_output.png", &render_out),
        ("render_input.png", &render_in),
        ("render_tiled.png", &tiled),
    ] {
        let png = material::try_encode_rgb_png8(img).map_err(anyhow::Error::from)?;
        write(o.dir, name, &png)?;
        files.push(ResultFile {
            name: name.into(),
            media_type: "image/png".into(),
            kind: "render".into(),
        });
    }
    if let Some(anim) = &o.spec.animation {
        files.extend(write_animation(eng, o, anim)?);
    }
    let mut previews: Vec<String> = std::fs::read_dir(o.dir.join("previews"))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str().map(|s| s.to_string()))
        .filter(|n| n.ends_with(".png"))
        .collect();
    previews.sort();
    for p in previews {
        files.push(ResultFile {
            name: format!("previews/{p}"),
            media_type: "image/png".into(),
            kind: "preview".into(),
        });
    }
    let report = serde_json::json!({
        "resolution": o.maps.shape()[3],
        "working_resolution": o.working_maps.shape()[3],
        "formats": o.spec.formats.iter().map(|f: &MapFormat| f.as_str()).collect::<Vec<_>>(),
        "seam_ratio": {
            "maps": material::seam_ratio(o.maps),
            "rendering": material::seam_ratio(&flat),
            "input_maps": material::seam_ratio(o.input_maps),
        },
        "seam_z": {
            "maps": material::seam_z(o.maps),
            "rendering": material::seam_z(&flat),
            "input_maps": material::seam_z(o.input_maps),
        },
        "seam_excess": {
            "maps": material::seam_excess(o.maps),
            "rendering": material::seam_excess(&flat),
            "input_maps": material::seam_excess(o.input_maps),
        },
        "render_l1_input_vs_output": mean_abs_diff(&render_in, &render_out),
    });
    Ok((files, report))
}

/// One orbit of the light takes this long, whatever the number of frames.
const ORBIT_MS: u32 = 4000;

/// The job's light at frame `i` of `n`: the same height (z), `radius` from the vertical axis
/// through the material's centre, starting at the light's own azimuth and turning
/// counter-clockwise seen from the camera. A directional light's direction turns the same way.
pub fn orbit_light(base: &LightInputs, radius: f32, i: u32, n: u32) -> LightInputs {
    let [x, y, z] = base.pos;
    let start = if x == 0.0 && y == 0.0 {
        0.0
    } else {
        y.atan2(x)
    };
    let a = start + std::f32::consts::TAU * i as f32 / n.max(1) as f32;
    LightInputs {
        pos: [radius * a.cos(), radius * a.sin(), z],
        ..base.clone()
    }
}

/// The relit animation: every frame rendered with the same graph as `render_output.png`, written
/// as `orbit/frame_NNN.png` and as one animated file.
fn write_animation(
    eng: &mut Graphs,
    o: &Outputs,
    anim: &Animation,
) -> Result<Vec<ResultFile>, RunError> {
    std::fs::create_dir_all(o.dir.join("orbit"))?;
    let mut files = Vec::new();
    let mut frames = Vec::with_capacity(anim.frames as usize);
    for i in 0..anim.frames {
        let frame = eng.render(
            o.working_maps,
            &orbit_light(o.light, anim.radius, i, anim.frames),
        )?;
        let name = format!("orbit/frame_{i:03}.png");
        let png = material::try_encode_rgb_png8(&frame).map_err(anyhow::Error::from)?;
        write(o.dir, &name, &png)?;
        files.push(ResultFile {
            name,
            media_type: "image/png".into(),
            kind: "frame".into(),
        });
        frames.push(frame);
    }
    let delay = u16::try_from(ORBIT_MS / anim.frames).unwrap_or(u16::MAX);
    let (name, media_type, bytes) = match anim.format {
        AnimationFormat::Apng => (
            "render_orbit.png",
            "image/png",
            material::encode_apng(&frames, delay),
        ),
        AnimationFormat::Webp => (
            "render_orbit.webp",
            "image/webp",
            material::encode_webp_animation(&frames, delay),
        ),
    };
    write(o.dir, name, &bytes.map_err(anyhow::Error::from)?)?;
    files.push(ResultFile {
        name: name.into(),
        media_type: media_type.into(),
        kind: "animation".into(),
    });
    Ok(files)
}

fn mean_abs_diff(a: &Array4<f32>, b: &Array4<f32>) -> f32 {
    let n = a.len().max(1) as f32;
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).abs())
        .sum::<f32>()
        / n
}
