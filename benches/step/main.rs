//! `cargo bench --bench step -- --bundle DIR --step transfer|projection [options]`
//!
//! Times the engine's optimisation step, the `engine::step::Step` a job's stage runs
//! (`bench.rs`: varying inputs, ORT run, gradient gather, Adam), and prints one JSON line `BENCH_JSON {...}`
//! with every step time, the per-phase medians and the process's peak RSS (VmHWM). Driven by
//! `deploy/bench.sh` (`make bench`), which runs each configuration in its own process so the
//! peak memory belongs to that configuration alone.
//!
//! Options: --runs N (10) --warmup N (2) --threads T (2, ORT intra-op threads per worker)
//! --workers K (1; K workers step concurrently, each with its own sessions) --pipeline
//! (prefetch the next step's style inputs during the run) --opt-level 0..3 (3) --spin / --no-spin
//! --no-mem-pattern --profile PREFIX (ORT profile) --dump DIR (write the first step's inputs for
//! the PyTorch reference) --label TEXT --seed S.

use std::path::PathBuf;
use std::sync::{Arc, Barrier};
use std::time::Instant;

mod bench;

use bench::{peak_rss_kib, StepBench, StepKind, StepTiming};
use material_transfer::engine::step::Step;
use material_transfer::runtime::{Bundle, SessionTuning};

struct Args {
    bundle: PathBuf,
    step: StepKind,
    runs: usize,
    warmup: usize,
    workers: usize,
    pipeline: bool,
    tuning: SessionTuning,
    dump: Option<PathBuf>,
    label: String,
    seed: u64,
}

fn parse() -> anyhow::Result<Args> {
    let mut a = Args {
        bundle: PathBuf::from("models/bundles/default"),
        step: StepKind::Transfer,
        runs: 10,
        warmup: 2,
        workers: 1,
        pipeline: false,
        tuning: SessionTuning::new(2),
        dump: None,
        label: String::new(),
        seed: 3,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut val = || {
            it.next()
                .ok_or_else(|| anyhow::anyhow!("{k} needs a value"))
        };
        match k.as_str() {
            "--bundle" => a.bundle = PathBuf::from(val()?),
            "--step" => a.step = StepKind::parse(&val()?)?,
            "--runs" => a.runs = val()?.parse()?,
            "--warmup" => a.warmup = val()?.parse()?,
            "--threads" => a.tuning.intra_threads = val()?.parse()?,
            "--workers" => a.workers = val()?.parse()?,
            "--pipeline" => a.pipeline = true,
            "--opt-level" => a.tuning.opt_level = val()?.parse()?,
            "--no-spin" => a.tuning.spinning = false,
            "--spin" => a.tuning.spinning = true,
            "--no-mem-pattern" => a.tuning.memory_pattern = false,
            "--profile" => a.tuning.profile = Some(PathBuf::from(val()?)),
            "--device" => a.tuning.device = val()?.parse().map_err(anyhow::Error::msg)?,
            "--dump" => a.dump = Some(PathBuf::from(val()?)),
            "--label" => a.label = val()?,
            "--seed" => a.seed = val()?.parse()?,
            "--bench" => {} // cargo bench passes this
            other => anyhow::bail!("unknown option {other}"),
        }
    }
    Ok(a)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Every worker's step timings after warm-up, and the longest worker's wall time.
fn time_workers<S: Step + Send + Sync>(
    benches: &mut [StepBench<S>],
    a: &Args,
) -> anyhow::Result<(Vec<StepTiming>, f64)> {
    let barrier = Arc::new(Barrier::new(a.workers));
    let results: Vec<anyhow::Result<(Vec<StepTiming>, f64)>> = std::thread::scope(|s| {
        let handles: Vec<_> = benches
            .iter_mut()
            .map(|b| {
                let barrier = barrier.clone();
                let (warmup, runs) = (a.warmup, a.runs);
                s.spawn(move || -> anyhow::Result<(Vec<StepTiming>, f64)> {
                    for _ in 0..warmup {
                        b.step()?;
                    }
                    barrier.wait();
                    let start = Instant::now();
                    let mut t = Vec::with_capacity(runs);
                    for _ in 0..runs {
                        t.push(b.step()?);
                    }
                    Ok((t, start.elapsed().as_secs_f64()))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("worker thread"))
            .collect()
    });
    let mut all: Vec<StepTiming> = Vec::new();
    let mut wall: f64 = 0.0;
    for r in results {
        let (t, w) = r?;
        wall = wall.max(w);
        all.extend(t);
    }
    Ok((all, wall))
}

/// The steps of every worker (each its own sessions and seed), dumped and timed; also the
/// graph they run and the seconds it took to open them.
fn bench<S: Step + Send + Sync>(
    a: &Args,
    open: impl Fn(u64) -> anyhow::Result<StepBench<S>>,
    extra: impl FnOnce(&S, &std::path::Path) -> anyhow::Result<Vec<serde_json::Value>>,
) -> anyhow::Result<(String, f64, Vec<StepTiming>, f64)> {
    let t_open = Instant::now();
    let mut benches = Vec::new();
    for w in 0..a.workers {
        let mut b = open(a.seed + w as u64)?;
        b.pipeline = a.pipeline;
        benches.push(b);
    }
    let open_s = t_open.elapsed().as_secs_f64();
    if let Some(dir) = &a.dump {
        benches[0].dump_inputs(dir, extra)?;
    }
    let graph = benches[0].step.graph().to_string();
    let (all, wall) = time_workers(&mut benches, a)?;
    Ok((graph, open_s, all, wall))
}

fn main() -> anyhow::Result<()> {
    let a = parse()?;
    let bundle = Arc::new(Bundle::load(&a.bundle)?);
    let (graph, open_s, all, wall) = match a.step {
        StepKind::Transfer => bench(
            &a,
            |seed| bench::transfer(&bundle, &a.tuning, seed),
            bench::dump_style_targets,
        )?,
        StepKind::Projection => bench(
            &a,
            |seed| bench::projection(&bundle, &a.tuning, seed),
            |_, _| Ok(Vec::new()),
        )?,
    };
    let totals: Vec<f64> = all.iter().map(|t| t.total_s).collect();
    let pick = |f: fn(&StepTiming) -> f64| median(&all.iter().map(f).collect::<Vec<_>>());
    let doc = serde_json::json!({
        "label": a.label,
        "bundle": bundle.info.name,
        "resolution": bundle.info.resolution,
        "step": graph,
        "workers": a.workers,
        "threads": a.tuning.intra_threads,
        "pipeline": a.pipeline,
        "opt_level": a.tuning.opt_level,
        "spinning": a.tuning.spinning,
        "memory_pattern": a.tuning.memory_pattern,
        "runs": a.runs,
        "warmup": a.warmup,
        "times_s": totals,
        "median_s": median(&totals),
        "min_s": totals.iter().cloned().fold(f64::INFINITY, f64::min),
        "max_s": totals.iter().cloned().fold(0.0, f64::max),
        "style_median_s": pick(|t| t.style_s),
        "run_median_s": pick(|t| t.run_s),
        "update_median_s": pick(|t| t.update_s),
        "wall_s": wall,
        "steps_per_s": (a.workers * a.runs) as f64 / wall,
        "open_s": open_s,
        "first_loss": all.first().map(|t| t.loss),
        "peak_rss_kib": peak_rss_kib(),
    });
    println!("BENCH_JSON {doc}");
    Ok(())
}
