//! `material-transfer run`: one local job through the same validation and runner as the
//! service, with a progress bar per phase, resumable after ctrl-c.

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use indicatif::{ProgressBar, ProgressStyle};

use super::args::RunArgs;
use crate::job::{JobControl, Phase, Progress, RunOutcome};
use crate::jobs::local::{Folder, LocalJob};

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
            for f in &files {
                println!("{}", args.out.join(&f.name).display());
            }
            if !summary.is_null() {
                eprintln!("{}", serde_json::to_string_pretty(&summary)?);
            }
            job.finish();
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
