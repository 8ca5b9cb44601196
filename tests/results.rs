//! What a job's maps are like, on the tiny bundle without HTTP: maps larger than the working
//! resolution (64 px) come back at their own size, tileable, in range and with their grain; a
//! material without an albedo gets no colour speckle; and the CPU renderer the full-resolution
//! step uses agrees with the bundle's render graph.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use image::{ImageBuffer, Luma, Rgb};

use crate::common::fixtures::png_of;
use material_transfer::engine::light::LightInputs;
use material_transfer::engine::{runner_factory, Graphs};
use material_transfer::job::spec::{self, Defaults, InputSummary};
use material_transfer::job::{JobContext, JobControl, Progress, RunOutcome};
use material_transfer::material::{self, DecodeLimits};
use material_transfer::runtime::{Bundle, SessionTuning};

fn tiny() -> Option<Arc<Bundle>> {
    let dir = crate::common::tiny_bundle()?;
    Some(Arc::new(Bundle::load(&dir).expect("tiny bundle loads")))
}

struct Quiet;
impl JobControl for Quiet {
    fn is_canceled(&self) -> bool {
        false
    }
    fn progress(&self, _: &Progress) {}
    fn preview_ready(&self, _: &str) {}
}

/// A periodic pattern of `n` px: a 4x4 grid of soft squares, with `grain` of a fine
/// checker-like wave above the working band (1/4 of `n` and finer).
fn pattern(n: u32, x: u32, y: u32, grain: f32, phase: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    let (u, v) = (x as f32 / n as f32, y as f32 / n as f32);
    let layout = 0.5 + 0.25 * (tau * 4.0 * u).sin() * (tau * 4.0 * v).sin();
    let f = n as f32 * 0.35;
    let fine = (tau * f * u + phase).sin() * (tau * (f - 3.0) * v).sin();
    (layout + grain * fine).clamp(0.0, 1.0)
}

/// Inputs of `n` px (roughness at `n / 2`), the fixture photo as the target.
fn inputs(dir: &Path, n: u32) -> BTreeMap<String, (u32, u32)> {
    std::fs::create_dir_all(dir).unwrap();
    let q = |v: f32| (v * 255.0).round() as u8;
    let albedo = ImageBuffer::from_fn(n, n, |x, y| {
        let v = pattern(n, x, y, 0.12, 0.0);
        Rgb([q(v), q(v * 0.8), q(v * 0.6)])
    });
    let normal = ImageBuffer::from_fn(n, n, |x, y| {
        let (a, b) = (pattern(n, x, y, 0.3, 1.0), pattern(n, y, x, 0.3, 2.0));
        let (nx, ny) = ((a - 0.5) * 0.5, (b - 0.5) * 0.5);
        let nz = (1.0 - nx * nx - ny * ny).sqrt();
        Rgb([q(nx * 0.5 + 0.5), q(ny * 0.5 + 0.5), q(nz * 0.5 + 0.5)])
    });
    let half = n / 2;
    let rough = ImageBuffer::from_fn(half, half, |x, y| {
        Luma([q(0.3 + 0.4 * pattern(half, x, y, 0.0, 0.0))])
    });
    std::fs::write(dir.join("albedo"), png_of(albedo)).unwrap();
    std::fs::write(dir.join("normal"), png_of(normal)).unwrap();
    std::fs::write(dir.join("roughness"), png_of(rough)).unwrap();
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/material/gravel_128.png");
    std::fs::copy(fx, dir.join("target0")).unwrap();
    BTreeMap::from([
        ("albedo".to_string(), (n, n)),
        ("normal".to_string(), (n, n)),
        ("roughness".to_string(), (half, half)),
    ])
}

/// A job on the inputs of `inputs`, the maps named in `without` left out.
fn job(
    bundle: &Arc<Bundle>,
    root: &Path,
    n: u32,
    spec_json: &str,
    without: &[&str],
) -> (JobContext, serde_json::Value) {
    let mut map_sizes = inputs(&root.join("inputs"), n);
    for name in without {
        std::fs::remove_file(root.join("inputs").join(name)).unwrap();
        map_sizes.remove(*name);
    }
    let defaults = Defaults::from_manifest(&bundle.manifest).unwrap();
    let summary = InputSummary {
        num_targets: 1,
        map_sizes,
        ..Default::default()
    };
    let spec = spec::resolve(
        &spec::parse(spec_json.as_bytes()).unwrap(),
        &defaults,
        &summary,
        || 1,
    )
    .unwrap();
    let ctx = JobContext {
        id: "full".into(),
        spec,
        input_dir: root.join("inputs"),
        output_dir: root.join("outputs"),
        checkpoint_path: root.join("checkpoint.bin"),
    };
    std::fs::create_dir_all(&ctx.output_dir).unwrap();
    let limits = DecodeLimits {
        working_side: Some(128),
        ..Default::default()
    };
    let factory = runner_factory(bundle.clone(), SessionTuning::new(1), limits).unwrap();
    let RunOutcome::Completed { summary, .. } = factory().unwrap().run(&ctx, &Quiet).unwrap()
    else {
        panic!("the job did not complete")
    };
    (ctx, summary)
}

const SPEC: &str = r#"{"prior": "pixel", "transfer": {"iterations": 4}, "refine": {"iterations": 3}, "seed": 2,
                      "outputs": {"formats": ["png16", "exr"]}}"#;

/// The maps a job wrote, read back as the engine reads uploads.
fn output_maps(dir: &Path, n: usize) -> ndarray::Array4<f32> {
    let read = |name: &str| {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        material::decode(&bytes, name, &DecodeLimits::default()).unwrap()
    };
    let (a, nm, r, s) = (
        read("albedo_16.png"),
        read("normal_16.png"),
        read("roughness_16.png"),
        read("specular_16.png"),
    );
    let inputs = material::MapInputs {
        albedo: Some(&a),
        normal: Some(&nm),
        roughness: Some(&r),
        specular: Some(&s),
    };
    material::maps_tensor(&inputs, n, Default::default())
}

#[test]
fn maps_come_back_at_their_size_tileable_and_with_their_grain() {
    let Some(bundle) = tiny() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (ctx, report) = job(&bundle, tmp.path(), 256, SPEC, &[]);
    assert_eq!(
        (ctx.spec.output_resolution, ctx.spec.working_resolution),
        (256, 64)
    );
    assert_eq!(ctx.spec.resampled_maps, vec!["roughness".to_string()]);
    assert_eq!(report["resolution"], 256);
    assert_eq!(report["working_resolution"], 64);
    for name in [
        "albedo_16.png",
        "normal_16.png",
        "roughness_16.png",
        "specular_16.png",
        "albedo.exr",
    ] {
        let bytes = std::fs::read(ctx.output_dir.join(name)).unwrap();
        let img = material::decode(&bytes, name, &DecodeLimits::default()).unwrap();
        assert_eq!((img.width, img.height), (256, 256), "{name}");
    }
    let render = image::open(ctx.output_dir.join("render_output.png")).unwrap();
    assert_eq!(
        render.width(),
        64,
        "renderings stay at the working resolution"
    );

    let full = &report["full_resolution"];
    let kept = full["detail_kept"].as_f64().unwrap();
    assert!(kept > 0.8, "the input's grain is kept: {kept}");
    let z = report["seam_z"]["maps"].as_f64().unwrap();
    assert!(z < 3.0, "the 256 px maps tile: seam z {z}");

    // What was written: the grain correlates with the input's, the maps tile, normals are unit.
    let out = output_maps(&ctx.output_dir, 256);
    let input = {
        let read = |name: &str| {
            let bytes = std::fs::read(ctx.input_dir.join(name)).unwrap();
            material::decode(&bytes, name, &DecodeLimits::default()).unwrap()
        };
        let (a, nm, r) = (read("albedo"), read("normal"), read("roughness"));
        let i = material::MapInputs {
            albedo: Some(&a),
            normal: Some(&nm),
            roughness: Some(&r),
            specular: None,
        };
        material::maps_tensor(&i, 256, Default::default())
    };
    let kept = material::detail_kept(&input, &out, 64).unwrap();
    assert!(kept > 0.8, "the written maps keep the grain: {kept}");
    let plain = material::resize_maps(&material::resize_maps(&out, 64), 256);
    let lost = material::detail_kept(&input, &plain, 64).unwrap();
    assert!(
        lost < 0.3,
        "an enlargement of the working result would keep {lost}"
    );
    assert!(material::seam_z(&out) < 3.0 && material::seam_excess(&out) <= 1.0);
}

#[test]
fn a_spec_may_ask_for_a_smaller_size() {
    let Some(bundle) = tiny() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let spec = SPEC.replace(
        r#""formats": ["png16", "exr"]"#,
        r#""formats": ["png8"], "resolution": 96"#,
    );
    let (ctx, report) = job(&bundle, tmp.path(), 256, &spec, &[]);
    assert_eq!(report["resolution"], 96);
    let img = image::open(ctx.output_dir.join("albedo.png")).unwrap();
    assert_eq!((img.width(), img.height()), (96, 96));
}

#[test]
fn the_cpu_renderer_agrees_with_the_render_graph() {
    let Some(bundle) = tiny() else { return };
    let defaults = Defaults::from_manifest(&bundle.manifest).unwrap();
    let mut graphs = Graphs::new(bundle.clone(), SessionTuning::new(1));
    let n = 64u32;
    let maps = ndarray::Array4::from_shape_fn((1, 9, n as usize, n as usize), |(_, c, y, x)| {
        let v = pattern(n, x as u32, y as u32, 0.2, c as f32) * 2.0 - 1.0;
        if c == 3 || c == 4 {
            v * 0.6
        } else {
            v
        }
    });
    for (name, preset) in &defaults.light_presets {
        let light = LightInputs::from_spec(preset);
        let graph = graphs.render(&maps, &light).unwrap();
        let cpu = material::render::render(&maps, &light.cpu());
        let worst = graph
            .iter()
            .zip(cpu.iter())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 2e-3,
            "light {name}: the renderers differ by up to {worst}"
        );
    }
}

/// The chroma of a job's albedo: the high-frequency part of each channel minus the luminance,
/// as the mean squared difference between neighbours.
fn chroma_roughness(albedo: &image::RgbImage) -> f64 {
    let (w, h) = albedo.dimensions();
    let chroma = |x: u32, y: u32| -> [f64; 3] {
        let p = albedo.get_pixel(x % w, y % h).0.map(|v| v as f64 / 255.0);
        let l = 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2];
        p.map(|v| v - l)
    };
    let mut sum = 0.0;
    for y in 0..h {
        for x in 0..w {
            let (c, r, d) = (chroma(x, y), chroma(x + 1, y), chroma(x, y + 1));
            sum += (0..3)
                .map(|i| (c[i] - r[i]).powi(2) + (c[i] - d[i]).powi(2))
                .sum::<f64>();
        }
    }
    sum / (w * h) as f64
}

#[test]
fn without_an_albedo_the_result_gets_no_colour_speckle() {
    let Some(bundle) = tiny() else { return };
    let speckle = |chroma_scale: f32| {
        let tmp = tempfile::tempdir().unwrap();
        let spec = format!(
            r#"{{"prior": "pixel", "transfer": {{"iterations": 30, "lr": 0.05}}, "refine": {{"iterations": 10, "lr": 0.05}},
                "seed": 5, "weights": {{"chroma_scale": {chroma_scale}}}}}"#
        );
        let (ctx, _) = job(&bundle, tmp.path(), 64, &spec, &["albedo"]);
        chroma_roughness(
            &image::open(ctx.output_dir.join("albedo.png"))
                .unwrap()
                .to_rgb8(),
        )
    };
    let (per_pixel, smooth) = (speckle(0.0), speckle(0.125));
    assert!(
        smooth < per_pixel * 0.2,
        "chroma from pixel to pixel: {smooth} with a smooth chroma, {per_pixel} per pixel"
    );
}
