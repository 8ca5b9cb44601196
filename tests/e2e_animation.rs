//! The relit animation end to end: the real binary on the tiny bundle, jobs asking for an APNG
//! and a WebP, both decoded here: frame count, frames identical to the PNG frames listed beside
//! them, frames that differ, and a light that goes round (the bright side of each frame turns by
//! one step of the orbit), all in the result ZIP.

use crate::common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{tiny_bundle, Server};

fn fixture(name: &str) -> String {
    let p: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/material")
        .join(name);
    format!("@{}", p.display())
}

/// Submit a job with `spec` and wait for it to succeed; its id.
fn run_job(server: &Server, spec: &str) -> String {
    let r = server.curl(
        &[
            "-X",
            "POST",
            "-F",
            &format!("spec={spec};type=application/json"),
            "-F",
            &format!("albedo={}", fixture("brick_128.png")),
            "-F",
            &format!("target={}", fixture("gravel_128.png")),
        ],
        "/jobs",
    );
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.body));
    let id = r.json()["id"].as_str().unwrap().to_string();
    let job = server.poll_json(&format!("/jobs/{id}"), Duration::from_secs(300), |v| {
        matches!(
            v["state"].as_str(),
            Some("succeeded" | "failed" | "canceled")
        )
    });
    assert_eq!(job["state"], "succeeded", "{job}");
    id
}

/// The listed files of a kind, in order.
fn files_of(result: &serde_json::Value, kind: &str) -> Vec<(String, String)> {
    result["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == kind)
        .map(|f| {
            (
                f["name"].as_str().unwrap().to_string(),
                f["media_type"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

fn rgb_of_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let img = image::load_from_memory(bytes).unwrap().to_rgb8();
    (img.width(), img.height(), img.into_raw())
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// For each frame, the direction (radians, counter-clockwise from +x, +y up) in which it is
/// brighter than the frames' mean: where the light sits. The mean takes out the material's own
/// pattern of bright and dark.
fn bright_sides(w: u32, h: u32, frames: &[Vec<u8>]) -> Vec<f64> {
    let lum = |f: &[u8], p: usize| f[3 * p..3 * p + 3].iter().map(|&v| v as f64).sum::<f64>();
    let n = (w * h) as usize;
    let mean: Vec<f64> = (0..n)
        .map(|p| frames.iter().map(|f| lum(f, p)).sum::<f64>() / frames.len() as f64)
        .collect();
    frames
        .iter()
        .map(|f| {
            let (mut sx, mut sy) = (0.0, 0.0);
            for (p, m) in mean.iter().enumerate() {
                let (x, y) = ((p % w as usize) as f64, (p / w as usize) as f64);
                let d = lum(f, p) - m;
                sx += d * (x + 0.5 - w as f64 / 2.0);
                sy += d * (h as f64 / 2.0 - y - 0.5);
            }
            sy.atan2(sx)
        })
        .collect()
}

/// Decoded frames of an APNG, as RGB.
fn apng_frames(bytes: &[u8]) -> (u32, Vec<Vec<u8>>) {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let actl = dec.info().animation_control.expect("an APNG has acTL");
    assert_eq!(actl.num_plays, 0, "loops forever");
    let mut frames = Vec::new();
    let mut buf = vec![0; dec.output_buffer_size().unwrap()];
    for _ in 0..actl.num_frames {
        let info = dec.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        frames.push(buf[..info.buffer_size()].to_vec());
    }
    assert!(dec.next_frame(&mut buf).is_err(), "no frame after the last");
    (actl.num_frames, frames)
}

fn webp_frames(bytes: &[u8]) -> (u32, Vec<Vec<u8>>) {
    let mut dec = image_webp::WebPDecoder::new(std::io::Cursor::new(bytes)).unwrap();
    assert!(dec.is_animated());
    assert!(!dec.has_alpha(), "opaque frames, decoded as RGB");
    let n = dec.num_frames();
    let mut buf = vec![0; dec.output_buffer_size().unwrap()];
    let mut frames = Vec::new();
    for _ in 0..n {
        dec.read_frame(&mut buf).unwrap();
        frames.push(buf.clone());
    }
    (n, frames)
}

/// The job's animation against its PNG frames: count, equality, differences, the orbit.
fn check_animation(server: &Server, id: &str, frames: usize, name: &str, media_type: &str) {
    let result = server.curl(&[], &format!("/jobs/{id}/result")).json();
    assert_eq!(
        files_of(&result, "animation"),
        vec![(name.to_string(), media_type.to_string())]
    );
    let listed = files_of(&result, "frame");
    assert_eq!(listed.len(), frames, "{listed:?}");
    let anim = server.curl(&[], &format!("/jobs/{id}/files/{name}"));
    assert_eq!(anim.header("content-type"), Some(media_type));
    let (n, decoded) = if media_type == "image/png" {
        apng_frames(&anim.body)
    } else {
        webp_frames(&anim.body)
    };
    assert_eq!(n as usize, frames);
    let mut size = (0, 0);
    for (i, ((file, mt), frame)) in listed.iter().zip(&decoded).enumerate() {
        assert_eq!(file, &format!("orbit/frame_{i:03}.png"));
        assert_eq!(mt, "image/png");
        let (w, h, png) = rgb_of_png(&server.curl(&[], &format!("/jobs/{id}/files/{file}")).body);
        assert_eq!(&png, frame, "frame {i} of {name} differs from {file}");
        size = (w, h);
    }
    let sides = bright_sides(size.0, size.1, &decoded);
    for i in 0..frames {
        let j = (i + 1) % frames;
        let d = mean_abs_diff(&decoded[i], &decoded[j]);
        assert!(d > 1.0, "frames {i} and {j} barely differ: {d}");
        // Each step turns the bright side by one step of the orbit, counter-clockwise.
        let step = std::f64::consts::TAU / frames as f64;
        let turn = (sides[j] - sides[i]).rem_euclid(std::f64::consts::TAU);
        assert!(
            (turn - step).abs() < step * 0.5,
            "frame {i} -> {j}: the light turned {turn:.2} rad, not {step:.2} (sides {sides:?})"
        );
    }
    let zip = server.curl(&[], &format!("/jobs/{id}/result.zip"));
    let archive = zip::ZipArchive::new(std::io::Cursor::new(zip.body)).expect("a zip");
    let names: Vec<&str> = archive.file_names().collect();
    let last = format!("orbit/frame_{:03}.png", frames - 1);
    assert!(
        names.contains(&name) && names.contains(&last.as_str()),
        "{names:?}"
    );
}

#[test]
fn a_job_writes_its_relit_animation_as_apng_and_webp() {
    let Some(bundle) = tiny_bundle() else { return };
    let server = Server::start(&bundle, &[]);
    let apng = run_job(
        &server,
        r#"{"projection": {"iterations": 3}, "transfer": {"iterations": 5}, "seed": 4, "animation": {"frames": 6}}"#,
    );
    let job = server.curl(&[], &format!("/jobs/{apng}")).json();
    assert_eq!(
        job["spec"]["animation"],
        serde_json::json!({"frames": 6, "format": "apng", "radius": 12.5}),
        "the point light straight above orbits at half its height"
    );
    check_animation(&server, &apng, 6, "render_orbit.png", "image/png");

    let webp = run_job(
        &server,
        r#"{"prior": "pixel", "transfer": {"iterations": 3}, "seed": 4,
            "animation": {"frames": 4, "format": "webp", "radius": 10}}"#,
    );
    check_animation(&server, &webp, 4, "render_orbit.webp", "image/webp");

    // Without `animation` there is none.
    let plain = run_job(&server, r#"{"transfer": {"iterations": 2}, "seed": 4}"#);
    let result = server.curl(&[], &format!("/jobs/{plain}/result")).json();
    assert!(files_of(&result, "animation").is_empty() && files_of(&result, "frame").is_empty());
}
