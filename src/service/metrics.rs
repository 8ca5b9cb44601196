//! The job system's counters and histograms since the process started, written in the
//! Prometheus text format (`GET /metrics`). Small enough that a metrics crate would add more
//! than it saves.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::{Mutex, MutexGuard};

use super::state::JobState;

/// Seconds a job ran, from a tiny test job to a long 512 px run.
const JOB_SECONDS: &[f64] = &[
    1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1200.0, 1800.0, 3600.0,
];
/// Seconds of one optimisation step (a few ms on the tiny bundle, seconds at 256 px and more).
const STEP_SECONDS: &[f64] = &[
    0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];
/// Bytes of one submission's parts, from a single small photo to the default 256 MiB limit.
const UPLOAD_BYTES: &[f64] = &[
    16384.0,
    65536.0,
    262144.0,
    1048576.0,
    4194304.0,
    16777216.0,
    67108864.0,
    268435456.0,
];

#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    /// Observations per bucket (not cumulative); the last one is above every bound.
    counts: Vec<u64>,
    sum: f64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len() + 1],
            sum: 0.0,
        }
    }

    fn observe(&mut self, v: f64) {
        if !v.is_finite() {
            return;
        }
        let i = self
            .bounds
            .iter()
            .position(|b| v <= *b)
            .unwrap_or(self.bounds.len());
        self.counts[i] += 1;
        self.sum += v;
    }

    fn write(&self, out: &mut String, name: &str, label: Option<(&str, &str)>) {
        let labels = |le: &str| match label {
            Some((k, v)) => format!("{{{k}=\"{v}\",le=\"{le}\"}}"),
            None => format!("{{le=\"{le}\"}}"),
        };
        let plain = match label {
            Some((k, v)) => format!("{{{k}=\"{v}\"}}"),
            None => String::new(),
        };
        let mut cumulative = 0;
        for (i, b) in self.bounds.iter().enumerate() {
            cumulative += self.counts[i];
            let _ = writeln!(out, "{name}_bucket{} {cumulative}", labels(&b.to_string()));
        }
        cumulative += self.counts[self.bounds.len()];
        let _ = writeln!(out, "{name}_bucket{} {cumulative}", labels("+Inf"));
        let _ = writeln!(out, "{name}_sum{plain} {}", self.sum);
        let _ = writeln!(out, "{name}_count{plain} {cumulative}");
    }
}

#[derive(Debug, Clone)]
struct Inner {
    finished: BTreeMap<&'static str, u64>,
    job_seconds: BTreeMap<&'static str, Histogram>,
    step_seconds: BTreeMap<&'static str, Histogram>,
    upload_bytes: Histogram,
}

/// What the service counts. Updated from workers and handlers; read at every scrape.
#[derive(Debug)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

impl Default for Metrics {
    fn default() -> Self {
        let terminal = || {
            JobState::ALL
                .into_iter()
                .filter(|s| s.is_terminal())
                .map(|s| s.as_str())
        };
        Metrics {
            inner: Mutex::new(Inner {
                // Every final state from the start, so a rate over it has a first sample.
                finished: terminal().map(|s| (s, 0)).collect(),
                job_seconds: terminal()
                    .map(|s| (s, Histogram::new(JOB_SECONDS)))
                    .collect(),
                step_seconds: BTreeMap::new(),
                upload_bytes: Histogram::new(UPLOAD_BYTES),
            }),
        }
    }
}

/// The live values that are not counted but read at scrape time.
#[derive(Debug, Clone, Copy)]
pub struct Gauges {
    pub queue_depth: usize,
    pub running: usize,
    pub workers: usize,
}

impl Metrics {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A job reached the final `state`.
    pub fn job_finished(&self, state: JobState) {
        *self.lock().finished.entry(state.as_str()).or_default() += 1;
    }

    /// A worker ran a job for `seconds` until it ended in `state`.
    pub fn job_ran(&self, state: JobState, seconds: f64) {
        if let Some(h) = self.lock().job_seconds.get_mut(state.as_str()) {
            h.observe(seconds);
        }
    }

    /// One optimisation step of `phase` took `seconds`.
    pub fn step(&self, phase: &'static str, seconds: f64) {
        self.lock()
            .step_seconds
            .entry(phase)
            .or_insert_with(|| Histogram::new(STEP_SECONDS))
            .observe(seconds);
    }

    /// A submission's parts were `bytes` long together.
    pub fn upload(&self, bytes: u64) {
        self.lock().upload_bytes.observe(bytes as f64);
    }

    /// Everything in the Prometheus text exposition format (version 0.0.4).
    pub fn render(&self, gauges: Gauges) -> String {
        let g = self.lock().clone();
        let mut out = String::new();
        fn head(out: &mut String, name: &str, kind: &str, help: &str) {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
        }
        head(
            &mut out,
            "material_transfer_queue_depth",
            "gauge",
            "Jobs waiting for a worker.",
        );
        let _ = writeln!(out, "material_transfer_queue_depth {}", gauges.queue_depth);
        head(
            &mut out,
            "material_transfer_jobs_running",
            "gauge",
            "Jobs a worker is running.",
        );
        let _ = writeln!(out, "material_transfer_jobs_running {}", gauges.running);
        head(
            &mut out,
            "material_transfer_workers",
            "gauge",
            "Worker threads.",
        );
        let _ = writeln!(out, "material_transfer_workers {}", gauges.workers);
        head(
            &mut out,
            "material_transfer_jobs_finished_total",
            "counter",
            "Jobs that reached a final state since the server started, by state.",
        );
        for (state, n) in &g.finished {
            let _ = writeln!(
                out,
                "material_transfer_jobs_finished_total{{state=\"{state}\"}} {n}"
            );
        }
        head(
            &mut out,
            "material_transfer_job_duration_seconds",
            "histogram",
            "How long a worker ran a job (its last attempt), by final state.",
        );
        for (state, h) in &g.job_seconds {
            h.write(
                &mut out,
                "material_transfer_job_duration_seconds",
                Some(("state", state)),
            );
        }
        head(
            &mut out,
            "material_transfer_step_duration_seconds",
            "histogram",
            "Seconds per optimisation step, by phase.",
        );
        for (phase, h) in &g.step_seconds {
            h.write(
                &mut out,
                "material_transfer_step_duration_seconds",
                Some(("phase", phase)),
            );
        }
        head(
            &mut out,
            "material_transfer_upload_bytes",
            "histogram",
            "Bytes of the parts of each submission.",
        );
        g.upload_bytes
            .write(&mut out, "material_transfer_upload_bytes", None);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_counters_start_at_zero() {
        let m = Metrics::default();
        m.upload(10_000);
        m.upload(100_000);
        m.upload(1 << 30);
        m.job_finished(JobState::Succeeded);
        m.job_ran(JobState::Succeeded, 2.0);
        m.job_finished(JobState::Canceled);
        m.step("transfer", 0.02);
        let text = m.render(Gauges {
            queue_depth: 3,
            running: 1,
            workers: 2,
        });
        for line in [
            "material_transfer_queue_depth 3",
            "material_transfer_jobs_running 1",
            "material_transfer_jobs_finished_total{state=\"succeeded\"} 1",
            "material_transfer_jobs_finished_total{state=\"failed\"} 0",
            "material_transfer_jobs_finished_total{state=\"canceled\"} 1",
            "material_transfer_job_duration_seconds_bucket{state=\"succeeded\",le=\"1\"} 0",
            "material_transfer_job_duration_seconds_bucket{state=\"succeeded\",le=\"5\"} 1",
            "material_transfer_job_duration_seconds_count{state=\"canceled\"} 0",
            "material_transfer_step_duration_seconds_bucket{phase=\"transfer\",le=\"0.05\"} 1",
            "material_transfer_upload_bytes_bucket{le=\"16384\"} 1",
            "material_transfer_upload_bytes_bucket{le=\"262144\"} 2",
            "material_transfer_upload_bytes_bucket{le=\"+Inf\"} 3",
            "material_transfer_upload_bytes_count 3",
        ] {
            assert!(text.lines().any(|l| l == line), "{line} missing in\n{text}");
        }
    }
}
