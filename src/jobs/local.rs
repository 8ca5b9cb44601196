//! `material-transfer run`: one job from a folder in the research layout, through the same validation and runner as the service, with a progress bar.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Map, Value};

use super::intake::{self, Upload, MAP_FIELDS};
use crate::config::RunArgs;
use crate::job::{Defaults, JobContext, JobControl, Phase, Progress, ResolvedSpec, RunOutcome};
use crate::runtime::Bundle;

const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "bmp", "exr", "tga"];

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

/// Files in `dir` whose stem (lower-cased) satisfies `want`, with an image extension, sorted.
fn images_where(dir: &Path, want: impl Fn(&str) -> bool) -> anyhow::Result<Vec<(String, PathBuf)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let (Some(stem), Some(ext)) = (path.file_stem(), path.extension()) else {
            continue;
        };
        let (stem, ext) = (
            stem.to_string_lossy().to_ascii_lowercase(),
            ext.to_string_lossy().to_ascii_lowercase(),
        );
        if IMAGE_EXTENSIONS.contains(&ext.as_str()) && want(&stem) {
            out.push((stem, path));
        }
    }
    out.sort();
    Ok(out)
}

fn read(field: &str, path: &Path) -> anyhow::Result<Upload> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Upload {
        field: field.to_string(),
        bytes: bytes.into(),
    })
}

/// The uploads and the spec JSON a folder in the research layout amounts to.
pub fn collect_folder(args: &RunArgs) -> anyhow::Result<(Vec<Upload>, Vec<u8>)> {
    let dir = &args.material;
    let mut uploads = Vec::new();
    for map in MAP_FIELDS {
        let found = images_where(dir, |s| s == map)?;
        if found.len() > 1 {
            anyhow::bail!(
                "{} has more than one {map} file: {:?}",
                dir.display(),
                found.iter().map(|f| &f.1).collect::<Vec<_>>()
            );
        }
        if let Some((_, path)) = found.first() {
            uploads.push(read(map, path)?);
        }
    }
    let targets: Vec<PathBuf> = if args.target.is_empty() {
        // target.jpg, or target0.jpg, target1.jpg, ... in index order.
        let mut found = images_where(dir, |s| {
            s == "target"
                || s.strip_prefix("target")
                    .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
        })?;
        found.sort_by_key(|(stem, _)| {
            stem.trim_start_matches("target")
                .parse::<u32>()
                .unwrap_or(0)
        });
        found.into_iter().map(|(_, p)| p).collect()
    } else {
        args.target.clone()
    };
    if targets.is_empty() {
        anyhow::bail!(
            "no target photo: pass --target FILE or put target.jpg (or target0.jpg, ...) in {}",
            dir.display()
        );
    }
    for (i, t) in targets.iter().enumerate() {
        uploads.push(read(&format!("target{i}"), t)?);
    }
    for (_, path) in images_where(dir, |s| s == "mat_mask" || s == "material_mask")? {
        uploads.push(read("material_mask", &path)?);
    }
    for (stem, path) in images_where(dir, |s| s.starts_with("target_mask"))? {
        uploads.push(read(&stem, &path)?);
    }

    let mut spec: Map<String, Value> = match &args.spec {
        Some(p) => {
            let text = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            match serde_json::from_slice(&text)
                .with_context(|| format!("{} is not JSON", p.display()))?
            {
                Value::Object(m) => m,
                _ => anyhow::bail!("{} must hold a JSON object", p.display()),
            }
        }
        None => Map::new(),
    };
    // The research config.json carries the rules; a spec that names its own rules wins.
    let config = dir.join("config.json");
    if config.is_file() && !spec.contains_key("rules") && !spec.contains_key("labels") {
        let text =
            std::fs::read(&config).with_context(|| format!("reading {}", config.display()))?;
        let cfg: Value = serde_json::from_slice(&text)
            .with_context(|| format!("{} is not JSON", config.display()))?;
        if let Some(labels) = cfg.get("labels") {
            spec.insert("labels".into(), labels.clone());
        }
        if let (Some(n), false) = (cfg.get("num_targets"), spec.contains_key("num_targets")) {
            spec.insert("num_targets".into(), n.clone());
        }
    }
    Ok((uploads, serde_json::to_vec(&Value::Object(spec))?))
}

/// Runs the job; Ok(false) when interrupted.
fn run_inner(args: &RunArgs) -> anyhow::Result<bool> {
    let bundle = Bundle::load(&args.engine.bundle)
        .with_context(|| format!("loading the bundle {}", args.engine.bundle.display()))?;
    let mut defaults = Defaults::from_manifest(&bundle.manifest)?;
    if let Some(every) = args.engine.preview_every {
        defaults.preview_every = every;
    }
    let (uploads, spec_json) = collect_folder(args)?;
    let limits = args.engine.decode_limits_for(&bundle.manifest);
    let mut job = intake::validate(Some(&spec_json), uploads, &defaults, &limits)?;

    // Work files live in <out>/.job so a second run of the same command resumes.
    let work = args.out.join(".job");
    let (input_dir, checkpoint) = (work.join("inputs"), work.join("checkpoint.bin"));
    let spec_file = work.join("spec.json");
    let previous: Option<ResolvedSpec> = std::fs::read(&spec_file)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let explicit_seed = serde_json::from_slice::<Value>(&spec_json)
        .ok()
        .and_then(|v| v.get("seed").cloned())
        .is_some();
    if let (Some(prev), false) = (&previous, explicit_seed) {
        job.spec.seed = prev.seed; // same job again: keep its seed so the checkpoint still fits
    }
    if previous.as_ref() != Some(&job.spec) {
        let _ = std::fs::remove_file(&checkpoint);
    }
    std::fs::create_dir_all(&input_dir)
        .with_context(|| format!("creating {}", input_dir.display()))?;
    for (name, bytes) in &job.inputs {
        std::fs::write(input_dir.join(name), bytes)?;
    }
    std::fs::write(&spec_file, serde_json::to_vec_pretty(&job.spec)?)?;

    let factory = crate::engine::runner_factory(Arc::new(bundle), args.engine.tuning(1), limits)?;
    let mut runner = factory()?;
    let ctx = JobContext {
        id: "local".into(),
        spec: job.spec.clone(),
        input_dir,
        output_dir: args.out.clone(),
        checkpoint_path: checkpoint,
    };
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
        job.spec.seed,
        args.out.display()
    );
    let outcome = runner.run(&ctx, &ctl)?;
    ctl.finish();
    match outcome {
        RunOutcome::Canceled => Ok(false),
        RunOutcome::Completed { files, summary } => {
            for f in &files {
                println!("{}", args.out.join(&f.name).display());
            }
            if !summary.is_null() {
                eprintln!("{}", serde_json::to_string_pretty(&summary)?);
            }
            let _ = std::fs::remove_dir_all(&work);
            Ok(true)
        }
    }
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
