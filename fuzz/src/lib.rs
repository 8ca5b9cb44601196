//! What the fuzz targets check, shared by `cargo fuzz` (fuzz_targets/) and the corpus replay in
//! `cargo test` (tests/fuzz_replay.rs): untrusted bytes give an API error with a 4xx status and
//! a `{code, message}` body, or a value the rest of the service can use; never a panic.

use std::cell::Cell;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::OnceLock;

use material_transfer::api::ApiError;
use material_transfer::error_code::ErrorCode;
use material_transfer::job::spec::{self, Defaults, InputSummary, SpecError, MAX_SEED};
use material_transfer::job::ResolvedSpec;
use material_transfer::material::{
    self, erosion_kernel, DecodeLimits, LabelMap, MapInputs, MaterialError, NormalConvention,
    RawImage, Sampling,
};
use material_transfer::service::intake::IntakeError;

const MANIFEST: &str = include_str!("../../models/bundles/tiny/manifest.json");

/// Limits scaled down from the server's defaults so one input stays cheap; the properties are
/// the same at any scale.
pub const LIMITS: DecodeLimits = DecodeLimits {
    max_pixels: 1 << 20,
    max_dimension: 2048,
    working_side: Some(64),
};

thread_local! {
    static OWN_PANICS: Cell<u32> = const { Cell::new(0) };
}

/// The service turns a panic inside a third-party decoder into `invalid_image` (decode.rs
/// catches it), so only panics raised in this crate's own code count; those are printed and
/// counted, caught or not. Replaces libFuzzer's hook, which aborts on every panic, caught or not:
/// an uncaught panic still aborts the fuzzer through libfuzzer-sys' own `catch_unwind`.
pub fn init() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let file = info.location().map(|l| l.file()).unwrap_or("");
        if !file.contains(".cargo") && !file.contains("/rustc/") {
            OWN_PANICS.with(|n| n.set(n.get() + 1));
            default_hook(info);
        }
    }));
}

pub fn defaults() -> &'static Defaults {
    static D: OnceLock<Defaults> = OnceLock::new();
    D.get_or_init(|| {
        let manifest = serde_json::from_str(MANIFEST).expect("the tiny manifest is JSON");
        Defaults::from_manifest(&manifest).expect("the tiny manifest has defaults")
    })
}

/// The error as a client sees it: a 4xx status, a code from the table, a message.
pub fn check_api_error(e: ApiError, input: &str) {
    let status = e.status();
    let body = e.body();
    let json = serde_json::to_value(&body).expect("an error body serialises");
    assert!(
        status.is_client_error(),
        "{status} for {input}: {json} (untrusted input must give a 4xx)"
    );
    let code = json["code"].as_str().expect("code is a string");
    assert!(
        ErrorCode::http().any(|c| c.as_str() == code),
        "code {code} not in the table"
    );
    assert!(
        json["message"].as_str().is_some_and(|m| !m.is_empty()),
        "no message: {json}"
    );
}

fn check_spec_error(e: SpecError) {
    assert!(
        e.field == "spec"
            || e.field.starts_with("spec.")
            || e.field.starts_with("material_mask")
            || e.field.starts_with("target"),
        "spec error names no request field: {e:?}"
    );
    check_api_error(IntakeError::Spec(e).into(), "a spec");
}

/// What the mask uploads offer: two targets, masks with a few labels each.
fn summaries() -> [InputSummary; 2] {
    let labels = |l: &[u8]| l.iter().copied().collect::<BTreeSet<u8>>();
    [
        InputSummary {
            num_targets: 1,
            ..Default::default()
        },
        InputSummary {
            num_targets: 2,
            material_labels: Some(labels(&[0, 128, 255])),
            target_labels: BTreeMap::from([(0, labels(&[0, 255])), (1, labels(&[7]))]),
            // Maps of two sizes, so `outputs.resolution` and the resampled list are reached.
            map_sizes: BTreeMap::from([
                ("albedo".to_string(), (1024, 1024)),
                ("normal".to_string(), (512, 512)),
            ]),
        },
    ]
}

/// A resolved spec is stored as JSON and read back by the engine, also after a restart.
pub fn check_resolved(r: &ResolvedSpec) {
    let json = serde_json::to_string(r).expect("a resolved spec serialises");
    let back: ResolvedSpec = serde_json::from_str(&json)
        .unwrap_or_else(|e| panic!("a stored spec does not read back ({e}): {json}"));
    assert_eq!(&back, r, "the stored spec reads back different: {json}");
    assert!(r.seed <= MAX_SEED);
    for lr in [r.projection.lr, r.transfer.lr]
        .into_iter()
        .chain(r.refine.map(|s| s.lr))
    {
        assert!(lr.is_finite() && lr > 0.0 && lr <= 1.0, "lr {lr}");
    }
    let w = &r.weights;
    for v in [w.style, w.content, w.normal_smoothness, w.reference]
        .iter()
        .chain(&w.style_layers)
    {
        assert!(v.is_finite() && *v >= 0.0, "weight {v}");
    }
    let l = &r.light;
    assert!(l.position.iter().chain(&l.camera).all(|v| v.is_finite()));
    assert!(l.power.iter().all(|p| p.is_finite() && *p >= 0.0));
    assert!(l.size.is_finite() && l.size > 0.0);
    assert!(!r.formats.is_empty());
    if let Some(a) = &r.animation {
        assert!((2..=spec::MAX_ANIMATION_FRAMES).contains(&a.frames));
        assert!(
            a.radius.is_finite() && a.radius > 0.0,
            "radius {}",
            a.radius
        );
    }
    assert!(r.rules.len() <= defaults().max_rules as usize);
    for rule in &r.rules {
        assert!(rule.target < r.num_targets, "rule names a missing target");
    }
    let _ = r.total_iterations();
}

/// Spec bytes (the `spec` part of `POST /jobs`).
pub fn spec(data: &[u8]) {
    match spec::parse(data) {
        Err(e) => check_spec_error(e),
        Ok(parsed) => {
            for inputs in summaries() {
                match spec::resolve(&parsed, defaults(), &inputs, || 7) {
                    Ok(r) => check_resolved(&r),
                    Err(e) => check_spec_error(e),
                }
            }
        }
    }
}

pub fn check_image(img: &RawImage) {
    let (w, h) = (img.width, img.height);
    assert!(w >= 1 && h >= 1, "{img:?}");
    assert!(
        w.max(h) < 2 * LIMITS.working_side.unwrap(),
        "not reduced to the working size: {img:?}"
    );
    assert!((1..=4).contains(&img.channels), "{img:?}");
    assert_eq!(img.data.len(), img.pixel_count() * img.channels as usize);
    assert!(img.data.iter().all(|v| v.is_finite()), "non-finite samples");
    if !img.linear {
        assert!(img.data.iter().all(|v| (0.0..=1.0).contains(v)));
    }
}

fn check_tensor(t: &ndarray::Array4<f32>, lo: f32, hi: f32, what: &str) {
    assert!(
        t.iter().all(|v| v.is_finite() && (lo..=hi).contains(v)),
        "{what} has values outside [{lo}, {hi}]"
    );
}

/// What the engine does with a decoded upload: each map slot, a photo, a label mask.
fn use_image(img: &RawImage) {
    let res = 32;
    let slots = [
        MapInputs {
            albedo: Some(img),
            ..Default::default()
        },
        MapInputs {
            normal: Some(img),
            ..Default::default()
        },
        MapInputs {
            roughness: Some(img),
            specular: Some(img),
            ..Default::default()
        },
    ];
    for inputs in &slots {
        if let Err(e) = material::validate_inputs(inputs) {
            check_api_error(e.into(), "a map");
            continue;
        }
        for convention in [NormalConvention::OpenGl, NormalConvention::DirectX] {
            let maps = material::maps_tensor(inputs, res, convention);
            check_tensor(&maps, -1.0, 1.0, "maps");
            // It may overshoot [-1, 1] (the engine clamps it); it must stay finite.
            let periodic = material::periodic_component(&maps);
            check_tensor(&periodic, f32::MIN, f32::MAX, "periodic maps");
        }
    }
    let photo = material::image_tensor(img, res);
    check_tensor(&photo, 0.0, 1.0, "photo");
    let (mean, sd) = material::lab_stats(
        (0..res * res).map(|i| [0, 1, 2].map(|c| photo[[0, c, i / res, i % res]])),
    );
    assert!(mean.iter().chain(&sd).all(|v| v.is_finite()));

    let mask = LabelMap::from_image(img);
    let labels = mask.distinct_labels();
    assert!(!labels.is_empty());
    let small = mask.resize_nearest(res as u32, res as u32);
    assert!(small.distinct_labels().is_subset(&labels));
    for &label in labels.iter().take(4) {
        let idx = small.region_indices(label, res as u32, res as u32, erosion_kernel(res));
        assert!(idx.iter().all(|&i| (0..(res * res) as i64).contains(&i)));
    }
}

/// Upload bytes (a map, photo or mask part of `POST /jobs`).
pub fn image(data: &[u8]) {
    let before = OWN_PANICS.with(Cell::get);
    let declared = material::declared_bytes(data, "target", &LIMITS);
    for sampling in [Sampling::Area, Sampling::Nearest] {
        let decoded = material::decode_as(data, "target", &LIMITS, sampling);
        assert_eq!(
            OWN_PANICS.with(Cell::get),
            before,
            "a panic in the service's own decoding code was caught as invalid_image"
        );
        match decoded {
            Err(e) => check_api_error(e.into(), "an image"),
            Ok(img) => {
                if let Err(e @ MaterialError::TooLarge { .. }) = &declared {
                    panic!("the header check refused it ({e}) but it decoded: {img:?}");
                }
                check_image(&img);
                use_image(&img);
            }
        }
    }
}
