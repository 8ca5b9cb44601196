//! Every kind of bad submission gets a 4xx `{code, message, field}` naming the field, in-process; the service keeps working afterwards.

use crate::common;

use axum::http::StatusCode;
use common::fixtures::{
    self, corrupt_png, jpeg, mask, not_an_image, png_declaring, png_rgb, truncated_png, Form,
};
use common::inproc::{Options, TestApp};

fn target_form(spec: &str) -> Form {
    Form::new()
        .text("spec", spec)
        .file("target", "t.jpg", &jpeg(16, 16))
}

#[tokio::test]
async fn wrong_content_type() {
    let app = TestApp::new(Options::default());
    let r = app
        .post_body("application/json", br#"{"transfer": {}}"#.to_vec(), true)
        .await;
    let v = r.expect_error(415, "unsupported_media_type", None);
    assert!(v["message"]
        .as_str()
        .unwrap()
        .contains("multipart/form-data"));
    app.post_body("multipart/form-data", b"x".to_vec(), true)
        .await
        .expect_error(415, "unsupported_media_type", None);
}

#[tokio::test]
async fn malformed_multipart() {
    let app = TestApp::new(Options::default());
    let (ct, body) = Form::new()
        .text("spec", "{}")
        .file("target", "t.jpg", &jpeg(8, 8))
        .unfinished();
    app.post_body(&ct, body, true)
        .await
        .expect_error(400, "invalid_multipart", None);
}

#[tokio::test]
async fn broken_images_name_their_field() {
    let app = TestApp::new(Options::default());
    let cases: [(&str, Vec<u8>, u16, &str); 5] = [
        ("albedo", corrupt_png(), 422, "invalid_image"),
        ("normal", truncated_png(), 422, "invalid_image"),
        ("roughness", not_an_image(), 415, "unknown_format"),
        ("specular", Vec::new(), 422, "invalid_image"),
        (
            "target0",
            b"GIF89a\x01\x00\x01\x00\x00\x00\x00;".to_vec(),
            422,
            "unsupported_image",
        ),
    ];
    for (field, bytes, status, code) in cases {
        let mut form = Form::new().text("spec", "{}");
        if field != "target0" {
            form = form.file("target", "t.jpg", &jpeg(16, 16));
        }
        let r = app.submit(form.file(field, "x.bin", &bytes)).await;
        r.expect_error(status, code, Some(field));
    }
}

#[tokio::test]
async fn grayscale_normal_map_is_refused() {
    let app = TestApp::new(Options::default());
    let r = app
        .submit(target_form("{}").file("normal", "n.png", &mask(16, 16, 0, 255)))
        .await;
    r.expect_error(422, "unsupported_image", Some("normal"));
}

#[tokio::test]
async fn absurd_dimensions_are_refused_before_decoding() {
    let app = TestApp::new(Options::default());
    let r = app
        .submit(target_form("{}").file("albedo", "bomb.png", &png_declaring(100_000, 100_000)))
        .await;
    let v = r.expect_error(413, "image_too_large", Some("albedo"));
    assert!(
        v["message"].as_str().unwrap().contains("100000x100000"),
        "{v}"
    );
    // Within the side limit but over the pixel budget.
    let r = app
        .submit(target_form("{}").file("albedo", "bomb.png", &png_declaring(8000, 8000)))
        .await;
    r.expect_error(413, "image_too_large", Some("albedo"));
}

#[tokio::test]
async fn uploads_over_the_limit() {
    let app = TestApp::new(Options {
        max_upload_bytes: 64 * 1024,
        ..Options::default()
    });
    let big = vec![7u8; 100 * 1024];
    // Declared by Content-Length (refused before reading) and streamed without one.
    let (ct, body) = target_form("{}").file("albedo", "big.png", &big).finish();
    let v =
        app.post_body(&ct, body.clone(), true)
            .await
            .expect_error(413, "payload_too_large", None);
    assert!(v["message"].as_str().unwrap().contains("65536"), "{v}");
    app.post_body(&ct, body, false)
        .await
        .expect_error(413, "payload_too_large", None);
    // Larger than axum's 2 MB default but within the configured limit: accepted.
    let app = TestApp::new(Options {
        max_upload_bytes: 8 * 1024 * 1024,
        ..Options::default()
    });
    let photo = fixtures::png_noise(1000, 1000);
    assert!(
        photo.len() > 2 * 1024 * 1024,
        "the test photo must exceed axum's default limit"
    );
    let r = app
        .submit(
            Form::new()
                .text("spec", "{}")
                .file("target", "t.png", &photo),
        )
        .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
}

#[tokio::test]
async fn field_names_are_checked() {
    let app = TestApp::new(Options::default());
    let r = app
        .submit(fixtures::simple_form("{}").file("texture", "x.png", &png_rgb(8, 8)))
        .await;
    r.expect_error(422, "unknown_field", Some("texture"));
    let r = app
        .submit(
            Form::new()
                .text("spec", "{}")
                .file("albedo", "a.png", &png_rgb(8, 8)),
        )
        .await;
    r.expect_error(422, "missing_field", Some("target"));
    let r = app
        .submit(fixtures::simple_form("{}").file("target0", "t.jpg", &jpeg(8, 8)))
        .await;
    r.expect_error(422, "duplicate_field", Some("target0"));
    let r = app
        .submit(fixtures::simple_form("{}").text("spec", "{}"))
        .await;
    r.expect_error(422, "duplicate_field", Some("spec"));
    let r = app
        .submit(fixtures::simple_form("{}").file("target2", "t.jpg", &jpeg(8, 8)))
        .await;
    r.expect_error(422, "missing_field", Some("target1"));
    let r = app
        .submit(fixtures::simple_form("{}").file("target_mask3", "m.png", &mask(8, 8, 0, 255)))
        .await;
    r.expect_error(422, "unknown_field", Some("target_mask3"));
}

#[tokio::test]
async fn spec_values_are_checked() {
    let app = TestApp::new(Options::default());
    let cases = [
        ("{", "invalid_spec", "spec"),
        ("[]", "invalid_spec", "spec"),
        (
            r#"{"transfer": {"lr": 5}}"#,
            "invalid_spec",
            "spec.transfer.lr",
        ),
        (
            r#"{"transfer": {"lr": -0.1}}"#,
            "invalid_spec",
            "spec.transfer.lr",
        ),
        (
            r#"{"projection": {"iterations": 1000000}}"#,
            "invalid_spec",
            "spec.projection.iterations",
        ),
        (
            r#"{"projection": {"iterations": 2.5}}"#,
            "invalid_spec",
            "spec.projection.iterations",
        ),
        (r#"{"refine": {"lr": 0}}"#, "invalid_spec", "spec.refine.lr"),
        (
            r#"{"weights": {"style": -1}}"#,
            "invalid_spec",
            "spec.weights.style",
        ),
        (
            r#"{"weights": {"style_layers": [1, 2, 3]}}"#,
            "invalid_spec",
            "spec.weights.style_layers",
        ),
        (
            r#"{"light": {"kind": "point", "size": -3}}"#,
            "invalid_spec",
            "spec.light.size",
        ),
        (
            r#"{"light": {"kind": "dir", "position": [0, 0, 0]}}"#,
            "invalid_spec",
            "spec.light.position",
        ),
        (r#"{"light": "sun"}"#, "invalid_spec", "spec.light"),
        (r#"{"loss": "mse"}"#, "invalid_spec", "spec.loss"),
        (r#"{"prior": "diffusion"}"#, "invalid_spec", "spec.prior"),
        (
            r#"{"normals": {"input": "vulkan"}}"#,
            "invalid_spec",
            "spec.normals.input",
        ),
        (
            r#"{"outputs": {"formats": []}}"#,
            "invalid_spec",
            "spec.outputs.formats",
        ),
        (
            r#"{"outputs": {"formats": ["tiff"]}}"#,
            "invalid_spec",
            "spec.outputs.formats[0]",
        ),
        (r#"{"seed": -1}"#, "invalid_spec", "spec.seed"),
        (r#"{"num_targets": 2}"#, "invalid_spec", "spec.num_targets"),
        (r#"{"iterations": 10}"#, "unknown_field", "spec.iterations"),
        (
            r#"{"transfer": {"steps": 10}}"#,
            "unknown_field",
            "spec.transfer.steps",
        ),
    ];
    for (spec, code, field) in cases {
        let r = app.submit(fixtures::simple_form(spec)).await;
        r.expect_error(422, code, Some(field));
    }
}

fn masked(spec: &str) -> Form {
    Form::new()
        .text("spec", spec)
        .file("target", "t.jpg", &jpeg(16, 16))
        .file("material_mask", "m.png", &mask(16, 16, 0, 255))
        .file("target_mask", "tm.png", &mask(16, 16, 0, 128))
}

#[tokio::test]
async fn rules_must_fit_the_masks() {
    let app = TestApp::new(Options::default());
    let rule = |m: u8, t: u32, l: u8| {
        format!(r#"{{"rules": [{{"material_label": {m}, "target": {t}, "target_label": {l}}}]}}"#)
    };
    // Masks without rules.
    app.submit(masked("{}"))
        .await
        .expect_error(422, "invalid_spec", Some("material_mask"));
    let r = app
        .submit(target_form("{}").file("target_mask", "tm.png", &mask(16, 16, 0, 128)))
        .await;
    r.expect_error(422, "invalid_spec", Some("target_mask0"));
    // A label the mask does not have, on either side.
    app.submit(masked(&rule(7, 0, 0))).await.expect_error(
        422,
        "invalid_spec",
        Some("spec.rules[0].material_label"),
    );
    let v = app.submit(masked(&rule(0, 0, 9))).await.expect_error(
        422,
        "invalid_spec",
        Some("spec.rules[0].target_label"),
    );
    assert!(
        v["message"].as_str().unwrap().contains("0, 128"),
        "lists the labels present: {v}"
    );
    // A target that was not uploaded.
    app.submit(masked(&rule(0, 1, 0))).await.expect_error(
        422,
        "invalid_spec",
        Some("spec.rules[0].target"),
    );
    // The research form, with a missing label.
    app.submit(masked(
        r#"{"labels": {"0": [0, 0], "255": [0, 77]}, "num_targets": 1}"#,
    ))
    .await
    .expect_error(422, "invalid_spec", Some("spec.labels.255.target_label"));
    app.submit(masked(r#"{"labels": {"zero": [0, 0]}}"#))
        .await
        .expect_error(422, "invalid_spec", Some("spec.labels.zero"));
    // Rules but no masks.
    let r = app.submit(target_form(&rule(0, 0, 0))).await;
    r.expect_error(422, "missing_field", Some("material_mask"));
    let r = app
        .submit(target_form(&rule(0, 0, 0)).file("material_mask", "m.png", &mask(16, 16, 0, 255)))
        .await;
    r.expect_error(422, "missing_field", Some("target_mask0"));
    // Two targets need rules.
    let r = app
        .submit(target_form("{}").file("target1", "t1.jpg", &jpeg(16, 16)))
        .await;
    r.expect_error(422, "invalid_spec", Some("spec.rules"));
    // More rules than the bundle supports (max_rules = 4).
    let many: Vec<String> = (0..5)
        .map(|i| format!(r#"{{"material_label": {i}, "target": 0, "target_label": 0}}"#))
        .collect();
    app.submit(masked(&format!(r#"{{"rules": [{}]}}"#, many.join(","))))
        .await
        .expect_error(422, "invalid_spec", Some("spec.rules"));
    // Both forms at once.
    app.submit(masked(r#"{"rules": [], "labels": {"0": [0, 0]}}"#))
        .await
        .expect_error(422, "invalid_spec", Some("spec.labels"));

    // And the good case: both forms give the same rules.
    let ok = app
        .submit(masked(
            r#"{"labels": {"0": [0, 128], "255": [0, 0]}, "num_targets": 1}"#,
        ))
        .await;
    assert_eq!(ok.status, StatusCode::ACCEPTED, "{}", ok.text());
    let rules = &ok.json()["spec"]["rules"];
    assert_eq!(
        rules[0],
        serde_json::json!({"material_label": 0, "target": 0, "target_label": 128})
    );
    assert_eq!(
        rules[1],
        serde_json::json!({"material_label": 255, "target": 0, "target_label": 0})
    );
}

#[tokio::test]
async fn two_targets_with_masks_are_accepted() {
    let app = TestApp::new(Options::default());
    let form = Form::new()
        .text(
            "spec",
            r#"{"labels": {"0": [0, 0], "255": [1, 0]}, "num_targets": 2}"#,
        )
        .file("albedo", "a.png", &png_rgb(16, 16))
        .file("target0", "t0.jpg", &jpeg(16, 16))
        .file("target1", "t1.jpg", &jpeg(20, 12))
        .file("mat_mask", "m.png", &mask(16, 16, 0, 255))
        .file("target_mask0", "m0.png", &mask(16, 16, 0, 255))
        .file("target_mask1", "m1.png", &mask(20, 12, 0, 0));
    let r = app.submit(form).await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    let id = r.json()["id"].as_str().unwrap().to_string();
    let inputs = app.service.layout().inputs(&id);
    let mut names: Vec<String> = std::fs::read_dir(inputs)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "albedo",
            "material_mask",
            "target0",
            "target1",
            "target_mask0",
            "target_mask1"
        ]
    );
}

#[tokio::test]
async fn bad_input_never_harms_the_service() {
    let app = TestApp::new(Options::default());
    for bytes in [
        corrupt_png(),
        truncated_png(),
        not_an_image(),
        png_declaring(u32::MAX, u32::MAX),
        png_declaring(0, 0),
    ] {
        let r = app
            .submit(target_form("{}").file("albedo", "x", &bytes))
            .await;
        assert!(r.status.is_client_error(), "{}: {}", r.status, r.text());
    }
    // Random bytes behind every image signature the decoders know.
    for sig in [
        &b"\x89PNG\r\n\x1a\n"[..],
        b"\xff\xd8\xff",
        b"BM",
        b"\x76\x2f\x31\x01",
    ] {
        for seed in 0..8u32 {
            let mut bytes = sig.to_vec();
            bytes.extend(
                (0..300u32)
                    .map(|i| (i.wrapping_mul(2654435761).wrapping_add(seed * 97) >> 13) as u8),
            );
            let r = app
                .submit(target_form("{}").file("albedo", "x", &bytes))
                .await;
            assert!(r.status.is_client_error(), "{}: {}", r.status, r.text());
        }
    }
    assert_eq!(app.get("/health").await.status, StatusCode::OK);
    let id = app.submit_ok("{}").await;
    app.wait_state(&id, "succeeded").await;
}

#[tokio::test]
async fn spec_is_one_json_document_and_seeds_stay_below_2_pow_53() {
    let app = TestApp::new(Options::default());
    let v = app
        .submit(target_form(r#"{"seed":1}{"transfer":{"iterations":-5}}"#))
        .await
        .expect_error(422, "invalid_spec", Some("spec"));
    assert!(
        v["message"]
            .as_str()
            .unwrap()
            .contains("after the JSON object"),
        "{v}"
    );
    app.submit(target_form(r#"{"seed": 18446744073709551615}"#))
        .await
        .expect_error(422, "invalid_spec", Some("spec.seed"));
    app.submit(target_form(r#"{"seed": 9007199254740992}"#))
        .await
        .expect_error(422, "invalid_spec", Some("spec.seed"));
    // The largest allowed seed, and trailing whitespace, pass.
    let r = app
        .submit(target_form("{\"seed\": 9007199254740991}\n  \n"))
        .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
    assert_eq!(r.json()["spec"]["seed"], 9007199254740991u64);
}

#[tokio::test]
async fn truncated_jpegs_and_header_bombs_are_refused() {
    let app = TestApp::new(Options {
        decode: material_transfer::material::DecodeLimits::default(),
        ..Options::default()
    });
    app.submit(
        Form::new()
            .text("spec", "{}")
            .file("target", "t.jpg", &fixtures::truncated_jpeg()),
    )
    .await
    .expect_error(422, "invalid_image", Some("target"));
    // 8000x8000 declared in a few hundred bytes: over the default pixel limit, refused from
    // the header (the old default of 64 Mi pixels decoded it to ~1 GB of f32).
    let bomb = fixtures::jpeg_declaring(8000, 8000);
    assert!(bomb.len() < 2000, "{}", bomb.len());
    let v = app
        .submit(target_form("{}").file("albedo", "bomb.jpg", &bomb))
        .await
        .expect_error(413, "image_too_large", Some("albedo"));
    assert!(v["message"].as_str().unwrap().contains("8000x8000"), "{v}");
    // 4096x4096 declared, 16x16 of data: within the limits, but decoding it would fill ~100 MiB
    // with grey.
    let short = fixtures::jpeg_declaring(4096, 4096);
    assert!(short.len() < 2000, "{}", short.len());
    let v = app
        .submit(target_form("{}").file("albedo", "short.jpg", &short))
        .await
        .expect_error(422, "invalid_image", Some("albedo"));
    assert!(
        v["message"]
            .as_str()
            .unwrap()
            .contains("too little image data"),
        "{v}"
    );
}

#[tokio::test]
async fn the_images_of_one_request_share_a_decoding_budget() {
    // Each 64x64 RGB image decodes to 12 KiB; three of them do not fit in 32 KiB.
    let app = TestApp::new(Options {
        max_decoded_bytes: 32 * 1024,
        ..Options::default()
    });
    let form = Form::new()
        .text("spec", "{}")
        .file("target", "t.png", &png_rgb(64, 64))
        .file("albedo", "a.png", &png_rgb(64, 64))
        .file("specular", "s.png", &png_rgb(64, 64));
    let v = app
        .submit(form)
        .await
        .expect_error(413, "image_too_large", None);
    assert!(
        v["message"]
            .as_str()
            .unwrap()
            .contains("--max-decoded-bytes"),
        "{v}"
    );
    let r = app
        .submit(
            Form::new()
                .text("spec", "{}")
                .file("target", "t.png", &png_rgb(64, 64)),
        )
        .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
}

#[tokio::test]
async fn unknown_parts_are_refused_before_their_bytes_are_read() {
    let app = TestApp::new(Options::default());
    // The unknown part never ends (no closing boundary): reading it would fail as a broken
    // body; refusing it by its name answers `unknown_field`.
    let (ct, body) = target_form("{}")
        .file("texture", "x.bin", &vec![1u8; 200_000])
        .unfinished();
    let v =
        app.post_body(&ct, body, true)
            .await
            .expect_error(422, "unknown_field", Some("texture"));
    assert!(
        v["message"]
            .as_str()
            .unwrap()
            .contains("unknown upload field"),
        "{v}"
    );
}

/// Uploads held in memory are bounded across submissions: while one body holds the whole budget
/// (`--max-buffered-upload-bytes`), the next waits, then gets 503 `uploads_busy` with Retry-After,
/// and gets through once the first lets go. (Every body was once buffered whole: ten 224 MiB
/// uploads took the server to 2.4 GiB.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_share_a_memory_budget() {
    use axum::body::Body;
    use axum::http::Request;
    use futures::StreamExt;
    use tower::ServiceExt;

    let app = TestApp::new(Options {
        max_upload_bytes: 1 << 20,
        max_buffered_upload_bytes: 1 << 20,
        upload_wait: std::time::Duration::from_millis(300),
        ..Options::default()
    });
    let (ct, body) = target_form("{}").finish();
    // A body that declares the whole budget and stalls after its first bytes.
    let first = body[..body.len() / 2].to_vec();
    let stalled = futures::stream::iter([Ok::<_, std::io::Error>(bytes::Bytes::from(first))])
        .chain(futures::stream::pending());
    let req = Request::post("/jobs")
        .header("content-type", &ct)
        .header("content-length", 1 << 20)
        .body(Body::from_stream(stalled))
        .unwrap();
    let holder = tokio::spawn(app.router.clone().oneshot(req));
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    let busy = app.post_body(&ct, body.clone(), true).await;
    busy.expect_error(503, "uploads_busy", None);
    assert_eq!(busy.headers["retry-after"], "5");
    holder.abort();
    let _ = holder.await;
    let r = app.post_body(&ct, body, true).await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{}", r.text());
}
