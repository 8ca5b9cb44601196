//! `material-transfer run` on a folder in the research layout (maps, target, masks, config.json) with the tiny bundle.

use crate::common;

use std::process::Command;

use common::fixtures::{jpeg, mask, png_rgb};
use common::tiny_bundle;

#[test]
fn run_a_research_layout_folder() {
    let Some(bundle) = tiny_bundle() else { return };
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("brick");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("albedo.png"), png_rgb(48, 48)).unwrap();
    std::fs::write(folder.join("normal.png"), png_rgb(48, 48)).unwrap();
    std::fs::write(folder.join("target.jpg"), jpeg(40, 40)).unwrap();
    std::fs::write(folder.join("mat_mask.png"), mask(48, 48, 0, 255)).unwrap();
    std::fs::write(folder.join("target_mask.png"), mask(40, 40, 255, 0)).unwrap();
    std::fs::write(
        folder.join("config.json"),
        r#"{"num_targets": 1, "labels": {"0": [0, 255], "255": [0, 0]}}"#,
    )
    .unwrap();
    let spec = dir.path().join("spec.json");
    std::fs::write(&spec, r#"{"projection": {"iterations": 3}, "transfer": {"iterations": 3}, "preview_every": 1, "seed": 9}"#)
        .unwrap();
    let out = dir.path().join("out");
    let run = Command::new(env!("CARGO_BIN_EXE_material-transfer"))
        .args(["run", "--intra-threads", "1", "--bundle"])
        .arg(&bundle)
        .arg("--material")
        .arg(&folder)
        .arg("--spec")
        .arg(&spec)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "run failed: {stderr}");
    // A short summary, not a line per file or the report itself: where the outputs are, the
    // losses, the report's path.
    let stdout = String::from_utf8_lossy(&run.stdout);
    let text = format!("{stdout}{stderr}");
    let previews = std::fs::read_dir(out.join("previews")).unwrap().count();
    assert!(previews >= 6, "a preview per iteration: {previews}");
    assert!(
        !text.contains("previews/projection_") && !text.contains("previews/transfer_"),
        "previews listed one by one:\n{text}"
    );
    assert!(
        !text.contains("\"stages\"") && !text.lines().any(|l| l.trim() == "{"),
        "the report printed whole:\n{text}"
    );
    let lines = text.lines().count();
    assert!(lines <= 12, "{lines} lines of output:\n{text}");
    let report = out.join("report.json");
    assert!(report.is_file());
    assert!(
        stdout.contains(&format!("{}", out.display()))
            && stdout.contains(&format!("{}", report.display())),
        "names the output folder and the report:\n{text}"
    );
    assert!(
        stdout.contains("transfer") && stdout.contains("loss"),
        "{text}"
    );
    assert!(
        !out.join(".job").exists(),
        "work files removed after success"
    );

    // A bad folder gives a clear error, not a panic.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let bad = Command::new(env!("CARGO_BIN_EXE_material-transfer"))
        .args(["run", "--bundle"])
        .arg(&bundle)
        .arg("--material")
        .arg(&empty)
        .arg("--out")
        .arg(dir.path().join("out2"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("no target photo"), "{stderr}");

    // --spec takes the JSON itself as well as a file's path.
    let inline = Command::new(env!("CARGO_BIN_EXE_material-transfer"))
        .args(["run", "--intra-threads", "1", "--bundle"])
        .arg(&bundle)
        .arg("--material")
        .arg(&folder)
        .args(["--spec", r#"{"projection": {"iterations": 2}, "transfer": {"iterations": 2}, "refine": null, "preview_every": 0}"#])
        .arg("--out")
        .arg(dir.path().join("out3"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&inline.stderr);
    assert!(
        inline.status.success(),
        "run with an inline spec failed: {stderr}"
    );
    assert!(dir.path().join("out3/albedo.png").is_file());
    let broken = Command::new(env!("CARGO_BIN_EXE_material-transfer"))
        .args(["run", "--bundle"])
        .arg(&bundle)
        .arg("--material")
        .arg(&folder)
        .args(["--spec", "{oops"])
        .arg("--out")
        .arg(dir.path().join("out4"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&broken.stderr);
    assert!(
        !broken.status.success() && stderr.contains("--spec is not JSON"),
        "{stderr}"
    );
}
