//! End to end, as a user would: the real binary on a free port with the tiny bundle, driven with
//! curl. A single-target job and a two-target job with label maps, streamed and polled to the
//! end, results downloaded and checked; a cancel. kill -9 and resume: `e2e_kill9.rs`.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{tiny_bundle, Server};

const LONG: Duration = Duration::from_secs(300);

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/material")
        .join(name)
}

fn write_mask(dir: &Path, name: &str, w: u32, h: u32, left: u8, right: u8) -> String {
    let img = image::GrayImage::from_fn(w, h, |x, _| {
        image::Luma([if x < w / 2 { left } else { right }])
    });
    let path = dir.join(name);
    img.save_with_format(&path, image::ImageFormat::Png)
        .unwrap();
    path.display().to_string()
}

fn at(p: PathBuf) -> String {
    format!("@{}", p.display())
}

fn submit(server: &Server, fields: &[(&str, String)]) -> String {
    let mut args: Vec<String> = vec!["-X".into(), "POST".into()];
    for (k, v) in fields {
        args.push("-F".into());
        args.push(format!("{k}={v}"));
    }
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let r = server.curl(&refs, "/jobs");
    assert_eq!(
        r.status,
        202,
        "submit failed: {}",
        String::from_utf8_lossy(&r.body)
    );
    let job = r.json();
    let id = job["id"].as_str().unwrap().to_string();
    assert_eq!(r.header("location"), Some(format!("/jobs/{id}").as_str()));
    id
}

fn wait_terminal(server: &Server, id: &str) -> serde_json::Value {
    server.poll_json(&format!("/jobs/{id}"), LONG, |v| {
        matches!(
            v["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        )
    })
}

fn png_size(bytes: &[u8]) -> (u32, u32, image::ColorType) {
    let img = image::load_from_memory(bytes).expect("a PNG");
    (img.width(), img.height(), img.color())
}

#[test]
fn single_target_job_streams_and_delivers_tileable_maps() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let spec = r#"{"projection": {"iterations": 10}, "transfer": {"iterations": 30, "lr": 0.05}, "seed": 9,
                   "preview_every": 10, "outputs": {"formats": ["png8", "png16", "exr"]}}"#;
    let id = submit(
        &server,
        &[
            ("spec", format!("{spec};type=application/json")),
            ("albedo", at(fixture("brick_128.png"))),
            ("target", at(fixture("gravel_128.png"))),
        ],
    );
    // The event stream ends by itself after the end event.
    let events = server.curl(&["-N"], &format!("/jobs/{id}/events"));
    let text = String::from_utf8_lossy(&events.body).to_string();
    for kind in [
        "event: state",
        "event: progress",
        "event: preview",
        "event: end",
    ] {
        assert!(text.contains(kind), "no `{kind}` in the stream:\n{text}");
    }
    assert!(
        text.contains("\"phase\":\"transfer\""),
        "no transfer progress:\n{text}"
    );
    let job = wait_terminal(&server, &id);
    assert_eq!(job["state"], "succeeded", "{job}");

    let result = server.curl(&[], &format!("/jobs/{id}/result")).json();
    let listed = result.to_string();
    for f in [
        "albedo.png",
        "normal_16.png",
        "roughness.exr",
        "render_tiled.png",
        "report.json",
    ] {
        assert!(listed.contains(f), "{f} not listed in {listed}");
    }
    // The 128 px albedo comes back at its size; the job works at the generator's 32 px.
    assert_eq!(job["spec"]["output_resolution"], 128, "{job}");
    assert_eq!(job["spec"]["working_resolution"], 32, "{job}");
    let albedo = server.curl(&[], &format!("/jobs/{id}/files/albedo.png"));
    assert_eq!(albedo.header("content-type"), Some("image/png"));
    assert_eq!(png_size(&albedo.body), (128, 128, image::ColorType::Rgb8));
    let normal16 = server.curl(&[], &format!("/jobs/{id}/files/normal_16.png"));
    assert_eq!(png_size(&normal16.body).2, image::ColorType::Rgb16);
    let exr = server.curl(&[], &format!("/jobs/{id}/files/roughness.exr"));
    assert!(
        exr.body.starts_with(&[0x76, 0x2f, 0x31, 0x01]),
        "not an EXR file"
    );
    let tiled = server.curl(&[], &format!("/jobs/{id}/files/render_tiled.png"));
    assert_eq!(png_size(&tiled.body).0, 64);

    let report = server
        .curl(&[], &format!("/jobs/{id}/files/report.json"))
        .json();
    let t = &report["stages"]["transfer"];
    assert!(
        t["best_loss"].as_f64().unwrap() < t["first_losses"]["loss"].as_f64().unwrap(),
        "loss did not go down: {t}"
    );
    let seam = report["seam_ratio"]["maps"].as_f64().unwrap();
    assert!(seam < 1.5, "output maps do not tile: seam ratio {seam}");
    // Seam of the tiled rendering as downloaded, measured here independently.
    let img = image::load_from_memory(&tiled.body).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    let col = |x: u32| -> f64 {
        (0..h)
            .map(|y| img.get_pixel(x, y).0.iter().map(|&v| v as f64).sum::<f64>())
            .sum()
    };
    let diff = |a: u32, b: u32| (col(a) - col(b)).abs();
    // A seam would be the largest step between neighbouring columns; a tile's wrap is an ordinary one.
    let seam_step = diff(w / 2 - 1, w / 2);
    let interior = (1..w - 1)
        .filter(|&x| x != w / 2)
        .map(|x| diff(x - 1, x))
        .fold(0.0f64, f64::max);
    assert!(
        seam_step <= interior,
        "visible seam in render_tiled.png: {seam_step} vs the largest interior step {interior}"
    );

    let zip = server.curl(&[], &format!("/jobs/{id}/result.zip"));
    assert_eq!(zip.status, 200);
    let archive = zip::ZipArchive::new(std::io::Cursor::new(zip.body)).expect("a zip");
    let names: Vec<&str> = archive.file_names().collect();
    assert!(
        names.contains(&"albedo.png") && names.contains(&"report.json"),
        "{names:?}"
    );
}

#[test]
fn two_targets_with_label_maps() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let dir = server.scratch().to_path_buf();
    let spec = r#"{"projection": {"iterations": 5}, "transfer": {"iterations": 15}, "seed": 2,
                   "rules": [{"material_label": 0, "target": 0, "target_label": 255},
                             {"material_label": 255, "target": 1, "target_label": 0}]}"#;
    let id = submit(
        &server,
        &[
            ("spec", format!("{spec};type=application/json")),
            ("albedo", at(fixture("brick_128.png"))),
            ("target0", at(fixture("gravel_128.png"))),
            ("target1", at(fixture("brick_128.png"))),
            (
                "material_mask",
                format!("@{}", write_mask(&dir, "mat.png", 64, 64, 0, 255)),
            ),
            (
                "target_mask0",
                format!("@{}", write_mask(&dir, "t0.png", 128, 128, 255, 0)),
            ),
            (
                "target_mask1",
                format!("@{}", write_mask(&dir, "t1.png", 128, 128, 0, 255)),
            ),
        ],
    );
    let job = wait_terminal(&server, &id);
    assert_eq!(job["state"], "succeeded", "{job}");
    let report = server
        .curl(&[], &format!("/jobs/{id}/files/report.json"))
        .json();
    assert!(report["stages"]["transfer"]["best_loss"]
        .as_f64()
        .unwrap()
        .is_finite());
    assert_eq!(job["spec"]["rules"].as_array().unwrap().len(), 2);
}

#[test]
fn cancel_stops_a_running_job() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let id = submit(&server, &[
        ("spec", r#"{"transfer": {"iterations": 100000}, "projection": {"iterations": 5}};type=application/json"#.into()),
        ("target", at(fixture("gravel_128.png"))),
    ]);
    server.poll_json(&format!("/jobs/{id}"), LONG, |v| v["phase"] == "transfer");
    let r = server.curl(&["-X", "POST"], &format!("/jobs/{id}/cancel"));
    assert!(
        r.status == 200 || r.status == 202,
        "cancel: {} {}",
        r.status,
        String::from_utf8_lossy(&r.body)
    );
    let job = wait_terminal(&server, &id);
    assert_eq!(job["state"], "canceled");
    assert!(job["progress"]["iteration"].as_u64().unwrap() < 100000);
    // Still readable, and deletable.
    assert_eq!(server.curl(&[], &format!("/jobs/{id}")).status, 200);
    assert_eq!(
        server
            .curl(&["-X", "DELETE"], &format!("/jobs/{id}"))
            .status,
        204
    );
    assert_eq!(server.curl(&[], &format!("/jobs/{id}")).status, 404);
}

/// Runs `material-transfer serve` with `args` on a free port and waits up to 30 s for it to
/// exit: its exit status (`None`: still running, then killed) and what it wrote to stderr.
fn serve_expecting_exit(
    args: &[&std::ffi::OsStr],
    log: &Path,
) -> (Option<std::process::ExitStatus>, String) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_material-transfer"))
        .args(["serve", "--bind", "127.0.0.1:0"])
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .expect("starting the server");
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    (status, std::fs::read_to_string(log).unwrap_or_default())
}

/// A second server on a data folder in use exits at once and names the first; it once started,
/// took the running job for interrupted and ran it alongside (the job then failed).
#[test]
fn a_second_server_on_a_data_folder_in_use_exits_naming_the_first() {
    let Some(bundle) = tiny_bundle() else { return };
    let first = Server::start(&bundle, &[]);
    let (status, stderr) = serve_expecting_exit(
        &[
            "--bundle".as_ref(),
            bundle.as_os_str(),
            "--data-dir".as_ref(),
            first.data_dir.as_os_str(),
        ],
        &first.scratch().join("second.log"),
    );
    assert!(
        status.is_some_and(|s| !s.success()),
        "the second server kept running on the folder in use: {stderr}"
    );
    assert!(stderr.contains("in use by another server"), "{stderr}");
    assert!(
        stderr.contains(&format!("pid {}", first.pid().unwrap())),
        "{stderr}"
    );
    assert_eq!(
        first.curl(&[], "/health").status,
        200,
        "the first one still serves"
    );
}

/// `--device cuda` where CUDA cannot run (a build without the feature, or the CPU-only ONNX
/// Runtime wheel the tests load) stops the server at start and says what is missing.
#[test]
fn a_server_asked_for_cuda_without_it_exits_saying_what_is_missing() {
    let Some(bundle) = tiny_bundle() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (status, stderr) = serve_expecting_exit(
        &[
            "--bundle".as_ref(),
            bundle.as_os_str(),
            "--data-dir".as_ref(),
            dir.path().join("data").as_os_str(),
            "--device".as_ref(),
            "cuda".as_ref(),
        ],
        &dir.path().join("server.log"),
    );
    assert!(status.is_some_and(|s| !s.success()), "{stderr}");
    assert!(
        stderr.contains("no CUDA execution provider") || stderr.contains("no CUDA support"),
        "{stderr}"
    );
}
