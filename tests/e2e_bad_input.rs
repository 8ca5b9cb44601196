//! The real binary on a free port with the tiny bundle, driven by curl: every bad input gets a 4xx `{code, message}` naming the field, and the server stays up.

use crate::common;

use std::path::{Path, PathBuf};

use common::fixtures::{
    corrupt_png, jpeg, mask, not_an_image, png_declaring, png_noise, png_rgb, truncated_png,
};
use common::{tiny_bundle, Server};

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// `-F name=@path` for curl.
fn part(name: &str, path: &Path) -> String {
    format!("{name}=@{}", path.display())
}

#[test]
fn bad_inputs_over_http() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(
        &bundle,
        &[
            "--max-upload-bytes",
            "1000000",
            "--max-image-pixels",
            "1000000",
        ],
    );
    let dir = server.scratch().to_path_buf();
    let target = write(&dir, "target.jpg", &jpeg(32, 32));
    let t = part("target", &target);
    let post = |extra: &[String]| {
        let mut args: Vec<&str> = vec!["-X", "POST"];
        for e in extra {
            args.push("-F");
            args.push(e);
        }
        server.curl(&args, "/jobs")
    };

    // The service is up and says what it runs.
    assert_eq!(server.curl(&[], "/health").json()["status"], "ok");
    let models = server.curl(&[], "/models").json();
    assert_eq!(models["models"][0]["name"], "tiny", "{models}");

    // Wrong content type.
    let r = server.curl(
        &[
            "-X",
            "POST",
            "-H",
            "Content-Type: application/json",
            "-d",
            "{}",
        ],
        "/jobs",
    );
    r.expect_error(415, "unsupported_media_type");

    // Corrupt, truncated and unknown images, each named.
    for (field, bytes, status, code) in [
        ("albedo", corrupt_png(), 422, "invalid_image"),
        ("normal", truncated_png(), 422, "invalid_image"),
        ("roughness", not_an_image(), 415, "unknown_format"),
    ] {
        let f = write(&dir, &format!("{field}.bin"), &bytes);
        let v = post(&[t.clone(), part(field, &f)]).expect_error(status, code);
        assert_eq!(v["field"], field, "{v}");
    }

    // Decompression bomb: declared 50000 x 50000 in a file of a few bytes.
    let bomb = write(&dir, "bomb.png", &png_declaring(50_000, 50_000));
    let v = post(&[t.clone(), part("albedo", &bomb)]).expect_error(413, "image_too_large");
    assert_eq!(v["field"], "albedo");

    // Upload over --max-upload-bytes (a valid, incompressible image of ~1.2 MB).
    let big = write(&dir, "big.png", &png_noise(640, 640));
    assert!(std::fs::metadata(&big).unwrap().len() > 1_000_000);
    post(&[t.clone(), part("albedo", &big)]).expect_error(413, "payload_too_large");

    // Masks without rules; rules naming missing labels or targets; out-of-range numbers.
    let m = write(&dir, "mat_mask.png", &mask(32, 32, 0, 255));
    let tm = write(&dir, "target_mask.png", &mask(32, 32, 0, 128));
    let masks = [part("material_mask", &m), part("target_mask", &tm)];
    let spec_file = |name: &str, json: &str| write(&dir, name, json.as_bytes());
    let v =
        post(&[t.clone(), masks[0].clone(), masks[1].clone()]).expect_error(422, "invalid_spec");
    assert_eq!(v["field"], "material_mask");
    let cases = [
        (
            r#"{"rules": [{"material_label": 9, "target": 0, "target_label": 0}]}"#,
            "spec.rules[0].material_label",
        ),
        (
            r#"{"rules": [{"material_label": 0, "target": 0, "target_label": 9}]}"#,
            "spec.rules[0].target_label",
        ),
        (
            r#"{"labels": {"0": [3, 0]}, "num_targets": 1}"#,
            "spec.labels.0.target",
        ),
        (r#"{"transfer": {"lr": 7}}"#, "spec.transfer.lr"),
        (
            r#"{"projection": {"iterations": 1000001}}"#,
            "spec.projection.iterations",
        ),
    ];
    for (i, (json, field)) in cases.iter().enumerate() {
        let s = spec_file(&format!("spec{i}.json"), json);
        let mut parts = vec![t.clone(), format!("spec=<{}", s.display())];
        if !field.starts_with("spec.transfer") && !field.starts_with("spec.projection") {
            parts.extend(masks.iter().cloned());
        }
        let v = post(&parts).expect_error(422, "invalid_spec");
        assert_eq!(v["field"], *field, "{json}: {v}");
    }
    // Unknown spec key and unknown upload field.
    let s = spec_file("typo.json", r#"{"transfer": {"iteration": 3}}"#);
    let v = post(&[t.clone(), format!("spec=<{}", s.display())]).expect_error(422, "unknown_field");
    assert_eq!(v["field"], "spec.transfer.iteration");
    let a = write(&dir, "a.png", &png_rgb(16, 16));
    let v = post(&[t.clone(), part("diffuse", &a)]).expect_error(422, "unknown_field");
    assert_eq!(v["field"], "diffuse");
    // No target at all.
    post(&[part("albedo", &a)]).expect_error(422, "missing_field");

    // Unknown job, unknown route.
    server
        .curl(&[], "/jobs/nope")
        .expect_error(404, "job_not_found");
    server
        .curl(&[], "/nope")
        .expect_error(404, "route_not_found");

    // Still alive and nothing was queued.
    assert_eq!(server.curl(&[], "/health").status, 200);
    assert!(server.curl(&[], "/jobs").json()["jobs"]
        .as_array()
        .unwrap()
        .is_empty());
    assert!(!server.log().contains("panicked"), "{}", server.log());
}

#[test]
fn sigterm_shuts_down_gracefully() {
    let Some(bundle) = tiny_bundle() else { return };
    let mut server = Server::start(&bundle, &[]);
    assert_eq!(server.curl(&[], "/health").status, 200);
    assert!(
        server.terminate(std::time::Duration::from_secs(30)),
        "exit after SIGTERM:\n{}",
        server.log()
    );
    // The same data dir opens again.
    let again = Server::start_in(&bundle, &server.data_dir.clone(), &[]);
    assert_eq!(again.curl(&[], "/health").status, 200);
}
