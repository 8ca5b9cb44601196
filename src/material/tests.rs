//! Cross-module tests of the material layer on the real sample cases in `../shared/samples`
//! (not part of the repository: every test here skips when the folder is absent).

use std::path::PathBuf;

use super::*;

fn samples() -> Option<PathBuf> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/samples");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: {} is absent", dir.display());
        None
    }
}

fn load(dir: &std::path::Path, case: &str, file: &str) -> RawImage {
    let bytes = std::fs::read(dir.join(case).join(file)).unwrap();
    decode(&bytes, file, &DecodeLimits::default()).unwrap_or_else(|e| panic!("{case}/{file}: {e}"))
}

fn mean(t: &ndarray::Array4<f32>, c: usize) -> f32 {
    let p = t.slice(ndarray::s![0, c, .., ..]);
    p.sum() / p.len() as f32
}

#[test]
fn every_sample_image_decodes() {
    let Some(dir) = samples() else { return };
    let mut n = 0;
    for case in std::fs::read_dir(&dir).unwrap() {
        let case = case.unwrap().path();
        if !case.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&case).unwrap() {
            let f = f.unwrap().path();
            let ext = f.extension().and_then(|e| e.to_str()).unwrap_or("");
            if !["png", "jpg", "bmp", "exr"].contains(&ext) {
                continue;
            }
            let img = decode(
                &std::fs::read(&f).unwrap(),
                "sample",
                &DecodeLimits::default(),
            )
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            assert!(
                img.width > 0
                    && img
                        .data
                        .iter()
                        .all(|v| v.is_finite() && (0.0..=1.0).contains(v))
            );
            n += 1;
        }
    }
    assert!(n >= 20, "found {n} images");
}

#[test]
fn tile_case() {
    let Some(dir) = samples() else { return };
    let albedo = load(&dir, "tile", "albedo.png");
    let normal = load(&dir, "tile", "normal.png");
    let rough = load(&dir, "tile", "roughness.bmp");
    let spec = load(&dir, "tile", "specular.bmp");
    assert_eq!((albedo.channels, albedo.bit_depth), (4, 16));
    assert_eq!((normal.channels, normal.bit_depth), (4, 16));
    assert_eq!((spec.channels, spec.bit_depth), (3, 8));
    assert_eq!(rough.bit_depth, 8);
    // The 16-bit files really use more than 256 levels.
    let levels: std::collections::BTreeSet<u32> = normal
        .plane(0)
        .iter()
        .map(|v| (v * 65535.0).round() as u32)
        .collect();
    assert!(levels.len() > 256, "{} levels", levels.len());

    let inputs = MapInputs {
        albedo: Some(&albedo),
        normal: Some(&normal),
        roughness: Some(&rough),
        specular: Some(&spec),
    };
    validate_inputs(&inputs).unwrap();
    for res in [512, 256] {
        let t = maps_tensor(&inputs, res, NormalConvention::OpenGl);
        assert_eq!(t.dim(), (1, 9, res, res));
        assert!(t.iter().all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
        // A real normal map points mostly up: x, y average near 0.
        assert!(mean(&t, 3).abs() < 0.2 && mean(&t, 4).abs() < 0.2);
    }
    // 16-bit round trip keeps the maps within 16-bit precision.
    let t = maps_tensor(&inputs, 512, NormalConvention::OpenGl);
    let files = encode_maps(&t, NormalConvention::OpenGl, MapFormat::Png16).unwrap();
    let back: Vec<RawImage> = files
        .iter()
        .map(|(n, b)| decode(b, n, &DecodeLimits::default()).unwrap())
        .collect();
    let again = maps_tensor(
        &MapInputs {
            albedo: Some(&back[0]),
            normal: Some(&back[1]),
            roughness: Some(&back[2]),
            specular: Some(&back[3]),
        },
        512,
        NormalConvention::OpenGl,
    );
    let err = t
        .iter()
        .zip(again.iter())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(err < 2e-3, "png16 round trip error {err}");

    let mask = LabelMap::from_image(&load(&dir, "tile", "mat_mask.png"));
    assert_eq!(
        mask.distinct_labels().into_iter().collect::<Vec<_>>(),
        vec![0, 255]
    );
    for res in [512u32, 256, 128, 64] {
        let k = erosion_kernel(res as usize);
        let a = mask.region_indices(0, res, res, k);
        let b = mask.region_indices(255, res, res, k);
        assert!(!a.is_empty() && !b.is_empty(), "{res}");
        assert!(a.len() + b.len() <= (res * res) as usize);
        assert!(a
            .iter()
            .chain(&b)
            .all(|&i| i >= 0 && i < (res * res) as i64));
    }
    // Both target masks are all label 0: the region is everything, erosion keeps it whole.
    let tmask = LabelMap::from_image(&load(&dir, "tile", "target_mask0.png"));
    assert_eq!(
        tmask.region_indices(0, 64, 64, erosion_kernel(64)).len(),
        64 * 64
    );
    let target = image_tensor(&load(&dir, "tile", "target0.jpg"), 512);
    assert_eq!(target.dim(), (1, 3, 512, 512));
}

#[test]
fn brick1_case() {
    let Some(dir) = samples() else { return };
    let normal = load(&dir, "brick1", "normal.png");
    assert_eq!(
        (normal.channels, normal.bit_depth, normal.width),
        (4, 16, 512)
    );
    let albedo = load(&dir, "brick1", "albedo.png");
    let rough = load(&dir, "brick1", "roughness.png");
    assert_eq!(rough.channels, 1);
    let inputs = MapInputs {
        albedo: Some(&albedo),
        normal: Some(&normal),
        roughness: Some(&rough),
        specular: None,
    };
    let t = maps_tensor(&inputs, 512, NormalConvention::OpenGl);
    assert!(
        t.slice(ndarray::s![0, 6..9, .., ..])
            .iter()
            .all(|&v| (v + 0.92).abs() < 1e-6),
        "default specular"
    );
    // The DirectX reading of the same file flips the mean green.
    let dx = maps_tensor(&inputs, 512, NormalConvention::DirectX);
    assert!((mean(&t, 4) + mean(&dx, 4)).abs() < 1e-4);

    let target = load(&dir, "brick1", "target.jpg");
    assert_eq!((target.width, target.height), (239, 239));
    for res in [512, 256] {
        let img = image_tensor(&target, res);
        assert_eq!(img.dim(), (1, 3, res, res));
        assert!(img.iter().all(|v| (0.0..=1.0).contains(v)));
    }
    let mat = LabelMap::from_image(&load(&dir, "brick1", "mat_mask.png"));
    let tgt =
        LabelMap::from_image(&load(&dir, "brick1", "target_mask.png")).resize_nearest(239, 239);
    for m in [&mat, &tgt] {
        assert_eq!(
            m.distinct_labels().into_iter().collect::<Vec<_>>(),
            vec![0, 255]
        );
        for res in [512u32, 256, 128, 64] {
            for label in [0u8, 255] {
                assert!(
                    !m.region_indices(label, res, res, erosion_kernel(res as usize))
                        .is_empty(),
                    "{res} {label}"
                );
            }
        }
    }
}

#[test]
fn sample_maps_are_usable_at_other_resolutions() {
    let Some(dir) = samples() else { return };
    for case in ["leather", "grass"] {
        let albedo = load(&dir, case, "albedo.png");
        let normal = load(&dir, case, "normal.png");
        let rough = load(&dir, case, "roughness.png");
        let inputs = MapInputs {
            albedo: Some(&albedo),
            normal: Some(&normal),
            roughness: Some(&rough),
            specular: None,
        };
        let t = maps_tensor(&inputs, 256, NormalConvention::OpenGl);
        let up = upsample2x_circular(&t);
        assert_eq!(up.dim(), (1, 9, 512, 512));
        assert!(up.iter().all(|v| v.is_finite() && (-1.0..=1.0).contains(v)));
        let big = resize_maps(&t, 700);
        assert_eq!(big.dim(), (1, 9, 700, 700));
        let files = encode_maps(&up, NormalConvention::DirectX, MapFormat::Exr).unwrap();
        assert_eq!(files.len(), 4);
        let preview = encode_rgb_png8(&tile2x2(&image_tensor(
            &load(&dir, case, "target.jpg"),
            128,
        )));
        assert!(preview.starts_with(b"\x89PNG"));
        eprintln!(
            "{case}: albedo seam ratio {:.3}",
            seam_ratio(&t.slice(ndarray::s![.., 0..3, .., ..]).to_owned())
        );
    }
}
