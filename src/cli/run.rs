//! `material-transfer run`: one local job through the same validation and runner as the
//! service, with a progress bar per phase, resumable after ctrl-c.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use indicatif::{ProgressBar, ProgressStyle};

use std::path::Path;

use serde_json::Value;

use super::args::RunArgs;
use crate::job::{JobControl, Phase, Progress, ResultFile, RunOutcome};
use crate::service::local::{Folder, LocalJob};

pub fn run(args: RunArgs) -> ExitCode {
    match run_inner(&args) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => {
            eprintln!("canceled; run the same command again to resume from the checkpoint");
            ExitCode::from(130)
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Runs the job; Ok(false) when interrupted.
fn run_inner(args: &RunArgs) -> anyhow::Result<bool> {
    let super::Loaded {
        bundle,
        defaults,
        decode,
    } = super::load(&args.engine)?;
    let folder = Folder {
        material: &args.material,
        targets: &args.target,
        spec: args.spec.as_deref(),
    };
    let job = LocalJob::prepare(&folder, &args.out, &defaults, &decode)?;
    let factory = crate::engine::runner_factory(Arc::new(bundle), args.engine.tuning(1), decode)?;
    let mut runner = factory()?;
    let ctl = BarControl::new();
    let cancel = ctl.canceled.clone();
    // ctrl-c asks the runner to stop at the next iteration (it checkpoints), instead of killing it.
    let _ = std::thread::Builder::new()
        .name("ctrl-c".into())
        .spawn(move || {
            if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_io()
                .build()
            {
                rt.block_on(async {
                    let _ = tokio::signal::ctrl_c().await;
                });
                cancel.store(true, Ordering::SeqCst);
            }
        });
    eprintln!(
        "seed {}; outputs go to {}",
        job.ctx.spec.seed,
        args.out.display()
    );
    let outcome = runner.run(&job.ctx, &ctl)?;
    ctl.finish();
    match outcome {
        RunOutcome::Canceled => Ok(false),
        RunOutcome::Completed { files, summary } => {
            for line in summary_lines(&args.out, &files, &summary) {
                println!("{line}");
            }
            job.finish();
            Ok(true)
        }
    }
}

/// What a finished run prints: where the outputs are, how long it took, each stage's losses and
/// where the report is. The report itself and every preview stay in the folder (a job writes
/// dozens of previews, and the report is a page of JSON).
fn summary_lines(out: &Path, files: &[ResultFile], report: &Value) -> Vec<String> {
    let names = |kind: &str| -> Vec<&str> {
        files
            .iter()
            .filter(|f| f.kind == kind)
            .map(|f| f.name.as_str())
            .collect()
    };
    let side = |key: &str| report.get(key).and_then(Value::as_u64);
    let size = match (side("resolution"), side("working_resolution")) {
        (Some(r), Some(w)) if r != w => format!("maps at {r} px (optimised at {w} px)"),
        (Some(r), _) => format!("maps at {r} px"),
        _ => "outputs".to_string(),
    };
    let took = report
        .get("wall_seconds")
        .and_then(Value::as_f64)
        .map_or(String::new(), |s| format!(" in {s:.1} s"));
    let mut lines = vec![format!("done{took}: {size} in {}", out.display())];
    let maps = names("map");
    if !maps.is_empty() {
        lines.push(format!("  {:<11} {}", "maps", maps.join(" ")));
    }
    let renders = names("render");
    if !renders.is_empty() {
        lines.push(format!("  {:<11} {}", "renderings", renders.join(" ")));
    }
    let frames = names("frame");
    let frames_in = frames
        .first()
        .and_then(|f| Path::new(f).parent())
        .map_or(String::new(), |d| format!(" in {}/", d.display()));
    for animation in names("animation") {
        let n = frames.len();
        lines.push(format!(
            "  {:<11} {animation}, {n} frames{frames_in}",
            "animation"
        ));
    }
    let previews = names("preview").len();
    if previews > 0 {
        lines.push(format!("  {:<11} {previews} in previews/", "previews"));
    }
    // In the order they ran (the report's keys are sorted).
    const ORDER: [&str; 3] = ["projection", "transfer", "refine"];
    let stages = report.get("stages").and_then(Value::as_object);
    let mut stages: Vec<(&String, &Value)> = stages.into_iter().flatten().collect();
    stages.sort_by_key(|(name, _)| ORDER.iter().position(|o| o == name).unwrap_or(ORDER.len()));
    for (name, stage) in stages {
        lines.push(format!("  {name:<11} {}", stage_line(stage)));
    }
    lines.push(format!("report: {}", out.join("report.json").display()));
    lines
}

/// One stage of the report: its iterations and its loss from first to last (and best).
fn stage_line(stage: &Value) -> String {
    let loss = |key: &str| {
        stage
            .get(key)
            .and_then(|l| l.get("loss"))
            .and_then(Value::as_f64)
    };
    let mut line = match stage.get("iterations").and_then(Value::as_u64) {
        Some(n) => format!("{n} iterations"),
        None => String::new(),
    };
    if let (Some(first), Some(last)) = (loss("first_losses"), loss("last_losses")) {
        line += &format!(", loss {} -> {}", figure(first), figure(last));
        if let Some(best) = stage.get("best_loss").and_then(Value::as_f64) {
            line += &format!(" (best {})", figure(best));
        }
    }
    if stage.get("stopped_early").and_then(Value::as_bool) == Some(true) {
        line += ", stopped early";
    }
    line
}

/// Four significant figures: losses run from thousandths to thousands.
fn figure(x: f64) -> String {
    let digits = if x == 0.0 || !x.is_finite() {
        0
    } else {
        (3 - x.abs().log10().floor() as i32).clamp(0, 6) as usize
    };
    format!("{x:.digits$}")
}

/// A progress bar per phase on stderr.
struct BarControl {
    canceled: Arc<AtomicBool>,
    bar: Mutex<Option<(Phase, ProgressBar)>>,
}

impl BarControl {
    fn new() -> Self {
        BarControl {
            canceled: Arc::new(AtomicBool::new(false)),
            bar: Mutex::new(None),
        }
    }

    fn finish(&self) {
        if let Some((_, bar)) = self.bar.lock().unwrap_or_else(|p| p.into_inner()).take() {
            bar.finish();
        }
    }
}

impl JobControl for BarControl {
    fn is_canceled(&self) -> bool {
        self.canceled.load(Ordering::SeqCst)
    }

    fn progress(&self, p: &Progress) {
        let mut g = self.bar.lock().unwrap_or_else(|p| p.into_inner());
        if g.as_ref().map(|(ph, _)| *ph) != Some(p.phase) {
            if let Some((_, old)) = g.take() {
                old.finish();
            }
            let bar = ProgressBar::new(p.total as u64);
            let style = ProgressStyle::with_template(
                "{prefix:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            bar.set_style(style);
            bar.set_prefix(p.phase.as_str());
            *g = Some((p.phase, bar));
        }
        if let Some((_, bar)) = g.as_ref() {
            bar.set_length(p.total as u64);
            bar.set_position(p.iteration as u64);
            if let Some(loss) = p.losses.get("loss") {
                bar.set_message(format!("loss {loss:.4}"));
            }
        }
    }

    fn preview_ready(&self, file: &str) {
        if let Some((_, bar)) = self.bar.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
            bar.println(format!("preview {file}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(name: &str, kind: &str) -> ResultFile {
        ResultFile {
            name: name.into(),
            media_type: "image/png".into(),
            kind: kind.into(),
        }
    }

    #[test]
    fn the_summary_is_short_and_names_where_things_are() {
        let mut files = vec![
            file("albedo.png", "map"),
            file("normal.png", "map"),
            file("render_output.png", "render"),
            file("render_orbit.png", "animation"),
            file("orbit/frame_000.png", "frame"),
            file("orbit/frame_001.png", "frame"),
            file("report.json", "report"),
        ];
        files.extend((0..40).map(|i| file(&format!("previews/transfer_{i:04}.png"), "preview")));
        let report = serde_json::json!({
            "resolution": 256,
            "working_resolution": 64,
            "wall_seconds": 12.34,
            "stages": {
                "refine": {"iterations": 2, "first_losses": {"loss": 0.5}, "last_losses": {"loss": 0.25}},
                "projection": {"iterations": 3, "first_losses": {"loss": 9.7609}, "last_losses": {"loss": 2.5817}, "best_loss": 2.5817},
                "transfer": {"iterations": 40, "first_losses": {"loss": 211.16}, "last_losses": {"loss": 114.1}, "best_loss": 114.1, "stopped_early": true},
            },
        });
        let out = Path::new("/tmp/out");
        let lines = summary_lines(out, &files, &report);
        assert_eq!(
            lines,
            [
                "done in 12.3 s: maps at 256 px (optimised at 64 px) in /tmp/out",
                "  maps        albedo.png normal.png",
                "  renderings  render_output.png",
                "  animation   render_orbit.png, 2 frames in orbit/",
                "  previews    40 in previews/",
                "  projection  3 iterations, loss 9.761 -> 2.582 (best 2.582)",
                "  transfer    40 iterations, loss 211.2 -> 114.1 (best 114.1), stopped early",
                "  refine      2 iterations, loss 0.5000 -> 0.2500",
                "report: /tmp/out/report.json",
            ]
        );
        assert_eq!(figure(0.000123456), "0.000123");
        assert_eq!(figure(12345.6), "12346");
    }
}
