//! Writing a finished job's results: maps in every requested format, renderings of input and
//! output, a 2x2 tiled rendering, and the numbers for the report.

use std::path::Path;

use ndarray::Array4;

use super::graphs::Graphs;
use super::light::LightInputs;
use crate::job::{ResolvedSpec, ResultFile, RunError};
use crate::material::{self, MapFormat};

pub struct Outputs<'a> {
    pub dir: &'a Path,
    pub maps: &'a Array4<f32>,
    pub input_maps: &'a Array4<f32>,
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
    let render_out = eng.render(o.maps, o.light)?;
    let render_in = eng.render(o.input_maps, o.light)?;
    let flat = eng.render(o.maps, &seam_light())?;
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

fn mean_abs_diff(a: &Array4<f32>, b: &Array4<f32>) -> f32 {
    let n = a.len().max(1) as f32;
    a.iter()
        .zip(b.iter())
        .map(|(x, y)| (x - y).abs())
        .sum::<f32>()
        / n
}
