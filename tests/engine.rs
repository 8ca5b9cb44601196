//! The engine on the tiny bundle, without HTTP: a job runs, the loss goes down, the output
//! tiles, the same seed gives the same result, and a stopped job resumes to the same result.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};

use material_transfer::engine::runner_factory;
use material_transfer::error_code::ErrorCode;
use material_transfer::job::spec::{self, Defaults, InputSummary};
use material_transfer::job::{JobContext, JobControl, Phase, Progress, RunError, RunOutcome};
use material_transfer::runtime::{Bundle, SessionTuning};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tiny() -> Option<Arc<Bundle>> {
    let dir = repo().join("models/bundles/tiny");
    if !dir.join("manifest.json").exists() {
        eprintln!("skipping: models/bundles/tiny is not exported");
        return None;
    }
    Some(Arc::new(Bundle::load(&dir).expect("tiny bundle loads")))
}

/// Inputs: albedo from a CC0 photo fixture, a target photo, optional masks split left/right.
fn job_dir(root: &Path, masks: bool) -> PathBuf {
    let input = root.join("inputs");
    std::fs::create_dir_all(&input).unwrap();
    let fx = repo().join("tests/fixtures/material");
    std::fs::copy(fx.join("brick_128.png"), input.join("albedo")).unwrap();
    std::fs::copy(fx.join("gravel_128.png"), input.join("target0")).unwrap();
    if masks {
        let half = |w: u32, h: u32, left: u8, right: u8| {
            crate::common::fixtures::png_of(image::GrayImage::from_fn(w, h, |x, _| {
                image::Luma([if x < w / 2 { left } else { right }])
            }))
        };
        std::fs::write(input.join("material_mask"), half(64, 64, 0, 255)).unwrap();
        std::fs::write(input.join("target_mask0"), half(48, 48, 255, 0)).unwrap();
    }
    input
}

#[derive(Default)]
struct Recorder {
    progress: Mutex<Vec<Progress>>,
    previews: Mutex<Vec<String>>,
    cancel_after: Option<(Phase, u32)>,
    canceled: AtomicU32,
}

impl JobControl for Recorder {
    fn is_canceled(&self) -> bool {
        if let Some((phase, it)) = self.cancel_after {
            let p = self.progress.lock().unwrap();
            if p.last()
                .is_some_and(|l| l.phase == phase && l.iteration >= it)
            {
                self.canceled.store(1, Ordering::SeqCst);
                return true;
            }
        }
        false
    }
    fn progress(&self, p: &Progress) {
        self.progress.lock().unwrap().push(p.clone());
    }
    fn preview_ready(&self, file: &str) {
        self.previews.lock().unwrap().push(file.to_string());
    }
}

fn context(bundle: &Bundle, root: &Path, spec_json: &str, masks: bool) -> JobContext {
    let defaults = Defaults::from_manifest(&bundle.manifest).unwrap();
    let parsed = spec::parse(spec_json.as_bytes()).unwrap();
    let mut summary = InputSummary {
        num_targets: 1,
        ..Default::default()
    };
    if masks {
        summary.material_labels = Some(BTreeSet::from([0, 255]));
        summary.target_labels.insert(0, BTreeSet::from([0, 255]));
    }
    let spec = spec::resolve(&parsed, &defaults, &summary, || 1).unwrap();
    let input_dir = job_dir(root, masks);
    let output_dir = root.join("outputs");
    std::fs::create_dir_all(&output_dir).unwrap();
    JobContext {
        id: "test".into(),
        spec,
        input_dir,
        output_dir,
        checkpoint_path: root.join("checkpoint.bin"),
    }
}

fn try_run(bundle: &Arc<Bundle>, ctx: &JobContext, ctl: &Recorder) -> Result<RunOutcome, RunError> {
    let factory =
        runner_factory(bundle.clone(), SessionTuning::new(1), Default::default()).unwrap();
    let mut runner = factory().unwrap();
    runner.run(ctx, ctl)
}

fn run(bundle: &Arc<Bundle>, ctx: &JobContext, ctl: &Recorder) -> RunOutcome {
    try_run(bundle, ctx, ctl).unwrap()
}

const SPEC: &str = r#"{"projection": {"iterations": 12}, "transfer": {"iterations": 25, "lr": 0.05}, "seed": 3, "preview_every": 10,
                      "outputs": {"formats": ["png8", "png16", "exr"]}}"#;

#[test]
fn single_target_job_lowers_the_loss_and_tiles() {
    let Some(bundle) = tiny() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let ctx = context(&bundle, tmp.path(), SPEC, false);
    let ctl = Recorder::default();
    let RunOutcome::Completed { files, summary } = run(&bundle, &ctx, &ctl) else {
        panic!("job did not complete")
    };
    let names: BTreeSet<String> = files.iter().map(|f| f.name.clone()).collect();
    for n in [
        "albedo.png",
        "normal_16.png",
        "roughness.exr",
        "specular.png",
        "render_output.png",
        "render_tiled.png",
        "report.json",
    ] {
        assert!(names.contains(n), "{n} missing from {names:?}");
        assert!(ctx.output_dir.join(n).is_file(), "{n} not written");
    }
    assert!(!ctl.previews.lock().unwrap().is_empty());
    let t = &summary["stages"]["transfer"];
    let first = t["first_losses"]["loss"].as_f64().unwrap();
    let best = t["best_loss"].as_f64().unwrap();
    assert!(
        best < first,
        "transfer loss did not go down: {first} -> {best}"
    );
    let p = &summary["stages"]["projection"];
    assert!(p["best_loss"].as_f64().unwrap() < p["first_losses"]["loss"].as_f64().unwrap());
    let seam = summary["seam_ratio"]["maps"].as_f64().unwrap();
    assert!(seam < 1.5, "output maps have a seam: ratio {seam}");
    let img = image::open(ctx.output_dir.join("albedo.png")).unwrap();
    assert_eq!((img.width(), img.height()), (32, 32));
    let tiled = image::open(ctx.output_dir.join("render_tiled.png")).unwrap();
    assert_eq!(tiled.width(), 64);
    assert!(
        !ctx.checkpoint_path.exists(),
        "checkpoint left behind after success"
    );
}

#[test]
fn same_seed_same_result_and_resume_reproduces_it() {
    let Some(bundle) = tiny() else { return };
    let a = tempfile::tempdir().unwrap();
    let ctx_a = context(&bundle, a.path(), SPEC, false);
    assert!(matches!(
        run(&bundle, &ctx_a, &Recorder::default()),
        RunOutcome::Completed { .. }
    ));

    // Stopped in the middle of the transfer (after its checkpoint at 10), then resumed.
    let b = tempfile::tempdir().unwrap();
    let ctx_b = context(&bundle, b.path(), SPEC, false);
    let stop = Recorder {
        cancel_after: Some((Phase::Transfer, 13)),
        ..Default::default()
    };
    assert!(matches!(run(&bundle, &ctx_b, &stop), RunOutcome::Canceled));
    assert!(ctx_b.checkpoint_path.exists());
    let resumed = Recorder::default();
    assert!(matches!(
        run(&bundle, &ctx_b, &resumed),
        RunOutcome::Completed { .. }
    ));
    let first = resumed.progress.lock().unwrap()[0].clone();
    assert_eq!(
        (first.phase, first.iteration),
        (Phase::Transfer, 14),
        "did not resume from the checkpoint"
    );
    for f in ["albedo.png", "normal_16.png", "roughness.exr"] {
        assert_eq!(
            std::fs::read(ctx_a.output_dir.join(f)).unwrap(),
            std::fs::read(ctx_b.output_dir.join(f)).unwrap(),
            "{f} differs"
        );
    }
}

#[test]
fn rules_with_label_maps_and_pixel_prior_with_refinement() {
    let Some(bundle) = tiny() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let spec = r#"{"transfer": {"iterations": 10}, "projection": {"iterations": 5}, "loss": "cramer",
                   "labels": {"0": [0, 255], "255": [0, 0]}, "num_targets": 1, "seed": 5}"#;
    let ctx = context(&bundle, tmp.path(), spec, true);
    let RunOutcome::Completed { summary, .. } = run(&bundle, &ctx, &Recorder::default()) else {
        panic!()
    };
    assert!(summary["stages"]["transfer"]["best_loss"]
        .as_f64()
        .unwrap()
        .is_finite());

    let tmp = tempfile::tempdir().unwrap();
    // The per-pixel graphs see the maps from a new origin each step; the rule regions follow it.
    let spec = r#"{"prior": "pixel", "transfer": {"iterations": 10}, "refine": {"iterations": 5}, "seed": 5,
                   "labels": {"0": [0, 255], "255": [0, 0]}, "num_targets": 1}"#;
    let ctx = context(&bundle, tmp.path(), spec, true);
    let RunOutcome::Completed { summary, .. } = run(&bundle, &ctx, &Recorder::default()) else {
        panic!()
    };
    assert_eq!(
        summary["resolution"].as_u64(),
        Some(64),
        "refinement did not reach its resolution"
    );
    assert!(summary["stages"].get("projection").is_none());
    let seam = summary["seam_ratio"]["maps"].as_f64().unwrap();
    assert!(seam < 1.5, "per-pixel output has a seam: {seam}");
    let z = summary["seam_z"]["maps"].as_f64().unwrap();
    assert!(z < 3.0, "per-pixel output has a seam: z {z}");
}

#[test]
fn refinement_at_a_second_resolution_writes_maps_of_that_size() {
    let Some(bundle) = tiny() else { return };
    assert_eq!(bundle.refine_resolutions(), vec![64, 128]);
    let tmp = tempfile::tempdir().unwrap();
    let spec = r#"{"prior": "pixel", "transfer": {"iterations": 3}, "refine": {"iterations": 2, "resolution": 128},
                   "seed": 4}"#;
    let ctx = context(&bundle, tmp.path(), spec, false);
    assert_eq!(ctx.spec.output_resolution, 128);
    let RunOutcome::Completed { summary, .. } = run(&bundle, &ctx, &Recorder::default()) else {
        panic!()
    };
    assert_eq!(summary["resolution"].as_u64(), Some(128));
    for name in ["albedo.png", "normal.png", "render_output.png"] {
        let img = image::open(ctx.output_dir.join(name)).unwrap();
        assert_eq!((img.width(), img.height()), (128, 128), "{name}");
    }
}

#[test]
fn devices_parse_and_a_cpu_build_refuses_cuda_plainly() {
    use material_transfer::runtime::{Device, GraphSession};
    assert_eq!("cpu".parse::<Device>(), Ok(Device::Cpu));
    assert_eq!("cuda".parse::<Device>(), Ok(Device::Cuda { device_id: 0 }));
    assert_eq!(
        "cuda:1".parse::<Device>(),
        Ok(Device::Cuda { device_id: 1 })
    );
    assert!("gpu"
        .parse::<Device>()
        .unwrap_err()
        .contains("cpu, cuda or cuda:N"));
    let Some(bundle) = tiny() else { return };
    material_transfer::runtime::ort_env::init().unwrap();
    let tuning = SessionTuning {
        device: Device::Cuda { device_id: 0 },
        ..SessionTuning::new(1)
    };
    let err = GraphSession::open_tuned(&bundle, "generator", &tuning)
        .err()
        .expect("no GPU here");
    if cfg!(feature = "cuda") {
        assert!(format!("{err:#}").contains("CUDA"), "{err:#}");
    } else {
        assert!(format!("{err:#}").contains("--features cuda"), "{err:#}");
    }
}

/// Mean of each albedo channel of a PNG result, in [0, 1].
fn mean_rgb(path: &Path) -> [f64; 3] {
    let img = image::open(path).unwrap().to_rgb8();
    let n = (img.width() * img.height()) as f64;
    let mut m = [0.0; 3];
    for p in img.pixels() {
        for c in 0..3 {
            m[c] += p[c] as f64 / 255.0 / n;
        }
    }
    m
}

#[test]
fn prepared_inputs_tile_and_start_from_the_photos_colours() {
    let Some(bundle) = tiny() else { return };
    // No optimisation at all: the result is the prepared start of the per-pixel prior.
    let spec = |prepare: bool| {
        format!(
            r#"{{"prior": "pixel", "transfer": {{"iterations": 0}}, "refine": null, "seed": 2,
                    "prepare": {{"tileable": {prepare}, "even_lighting": {prepare}, "match_colour": {prepare}}}}}"#
        )
    };
    let (on, off) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ctx_on = context(&bundle, on.path(), &spec(true), false);
    let ctx_off = context(&bundle, off.path(), &spec(false), false);
    // A red albedo that does not tile: a ramp from left to right under a fine checker.
    let ramp = image::RgbImage::from_fn(64, 64, |x, y| {
        let v = 40.0 + 2.5 * x as f32 + if (x / 4 + y / 4) % 2 == 0 { 12.0 } else { 0.0 };
        image::Rgb([(v + 40.0) as u8, (v * 0.4) as u8, (v * 0.3) as u8])
    });
    for ctx in [&ctx_on, &ctx_off] {
        ramp.save_with_format(ctx.input_dir.join("albedo"), image::ImageFormat::Png)
            .unwrap();
    }
    let RunOutcome::Completed { summary: s_on, .. } = run(&bundle, &ctx_on, &Recorder::default())
    else {
        panic!()
    };
    let RunOutcome::Completed { summary: s_off, .. } = run(&bundle, &ctx_off, &Recorder::default())
    else {
        panic!()
    };
    // The ramp jumps back at the wrap; its periodic component does not.
    let (z_on, z_off) = (
        s_on["seam_z"]["maps"].as_f64().unwrap(),
        s_off["seam_z"]["maps"].as_f64().unwrap(),
    );
    assert!(
        z_off > 3.0 && z_on < 3.0,
        "seam z without / with prepare.tileable: {z_off} / {z_on}"
    );
    // The rendering took the photo's colours (gravel: grey; the input: red), and closer than
    // an albedo matched to the photo alone would: the match corrects for the light's shading.
    let photo = mean_rgb(&repo().join("tests/fixtures/material/gravel_128.png"));
    let dist = |m: [f64; 3]| m.iter().zip(photo).map(|(a, b)| (a - b).abs()).sum::<f64>();
    let (d_on, d_off) = (
        dist(mean_rgb(&ctx_on.output_dir.join("render_output.png"))),
        dist(mean_rgb(&ctx_off.output_dir.join("render_output.png"))),
    );
    assert!(
        d_on < 0.25 * d_off,
        "rendering's mean distance to the photo with / without match_colour: {d_on} / {d_off}"
    );
}

#[test]
fn failures_say_whose_fault_they_are() {
    let Some(bundle) = tiny() else { return };
    let fast = r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 2}, "refine": null,
                   "labels": {"0": [0, 255], "255": [0, 0]}, "num_targets": 1, "seed": 1}"#;

    // A rule whose target mask is gone by the time the job runs: the inputs' fault.
    let tmp = tempfile::tempdir().unwrap();
    let ctx = context(&bundle, tmp.path(), fast, true);
    std::fs::remove_file(ctx.input_dir.join("target_mask0")).unwrap();
    let err = try_run(&bundle, &ctx, &Recorder::default())
        .err()
        .expect("fails");
    assert!(matches!(err, RunError::Input(_)), "{err:?}");
    assert_eq!(err.code(), ErrorCode::EngineError);
    assert!(err.to_string().contains("rule needs target_mask0"), "{err}");

    // Outputs that cannot be written (their folder is a file): a storage fault.
    let tmp = tempfile::tempdir().unwrap();
    let mut ctx = context(&bundle, tmp.path(), fast, true);
    std::fs::write(tmp.path().join("not_a_folder"), b"").unwrap();
    ctx.output_dir = tmp.path().join("not_a_folder");
    let err = try_run(&bundle, &ctx, &Recorder::default())
        .err()
        .expect("fails");
    assert!(matches!(err, RunError::Storage(_)), "{err:?}");
    assert_eq!(err.code(), ErrorCode::StorageError);

    // A graph the bundle cannot run (inputs it does not take): the engine's fault.
    let tmp = tempfile::tempdir().unwrap();
    let ctx = context(&bundle, tmp.path(), fast, true);
    let broken = tmp.path().join("bundle");
    std::fs::create_dir_all(&broken).unwrap();
    for entry in std::fs::read_dir(&bundle.dir).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, broken.join(path.file_name().unwrap())).unwrap();
    }
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(broken.join("manifest.json")).unwrap()).unwrap();
    manifest["graphs"]["projection"]["inputs"][0]["name"] = "no_such_input".into();
    std::fs::write(broken.join("manifest.json"), manifest.to_string()).unwrap();
    let broken = Arc::new(Bundle::load(&broken).unwrap());
    let err = try_run(&broken, &ctx, &Recorder::default())
        .err()
        .expect("fails");
    assert!(matches!(err, RunError::Engine(_)), "{err:?}");
    assert_eq!(err.code(), ErrorCode::EngineError);
}
