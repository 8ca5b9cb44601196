//! Worker threads: each builds one runner, takes jobs off the queue, runs them and records the outcome.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;
use tokio_util::sync::CancellationToken;

use super::files::Staged;
use super::queue::Next;
use super::shared::{Shared, WorkerStatus};
use super::state::JobState;
use super::store::{EventKind, JobError, JobRecord, StoreError, TransitionUpdate};
use crate::error_code::ErrorCode;
use crate::job::spec::PriorKind;
use crate::job::{
    JobContext, JobControl, JobRunner, Phase, Progress, ResolvedSpec, RunOutcome, RunnerFactory,
};

/// At most this many progress writes (and events) per second per job.
const PROGRESS_INTERVAL: Duration = Duration::from_millis(250);

/// Longest pause between two attempts to store an outcome while storage fails.
const RECORD_RETRY_MAX: Duration = Duration::from_secs(2);

pub(crate) fn spawn(
    index: usize,
    shared: Arc<Shared>,
    factory: RunnerFactory,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name(format!("worker-{index}"))
        .spawn(move || worker_main(index, &shared, &factory))
}

fn set_status(shared: &Shared, index: usize, status: WorkerStatus) {
    shared.health.send_modify(|all| {
        if let Some(slot) = all.get_mut(index) {
            *slot = status;
        }
    });
}

fn build(index: usize, shared: &Shared, factory: &RunnerFactory) -> Option<Box<dyn JobRunner>> {
    set_status(shared, index, WorkerStatus::Starting);
    match catch_unwind(AssertUnwindSafe(|| factory())) {
        Ok(Ok(r)) => {
            set_status(shared, index, WorkerStatus::Idle);
            Some(r)
        }
        Ok(Err(e)) => {
            tracing::error!(worker = index, "the job runner could not be built: {e:#}");
            set_status(
                shared,
                index,
                WorkerStatus::Failed {
                    error: format!("{e:#}"),
                },
            );
            None
        }
        Err(_) => {
            tracing::error!(worker = index, "building the job runner panicked");
            set_status(
                shared,
                index,
                WorkerStatus::Failed {
                    error: "building the job runner panicked".into(),
                },
            );
            None
        }
    }
}

fn worker_main(index: usize, shared: &Shared, factory: &RunnerFactory) {
    let Some(mut runner) = build(index, shared, factory) else {
        return;
    };
    while let Some(next) = shared.queue.next(&shared.storage) {
        let id = match &next {
            Next::Queued(id) => id.clone(),
            Next::Claimed(c) => {
                // Held from the claim on, so the heartbeat renews the lease at once.
                shared.token(&c.job.id);
                c.job.id.clone()
            }
        };
        set_status(shared, index, WorkerStatus::Busy { job_id: id.clone() });
        let span = tracing::info_span!("job", id = %id, worker = index);
        let healthy = span.in_scope(|| run_job(shared, runner.as_mut(), next));
        shared.forget_token(&id);
        if !healthy {
            // A runner that panicked may hold broken state: build a fresh one so the next job
            // is not affected.
            match build(index, shared, factory) {
                Some(r) => runner = r,
                None => return,
            }
        }
        set_status(shared, index, WorkerStatus::Idle);
    }
    set_status(shared, index, WorkerStatus::Stopped);
}

/// The job a worker took, started: recorded as running (the embedded queue hands out ids) or
/// already running under this replica's lease (the shared queue claims). `None` when there is
/// nothing to run.
fn start(shared: &Shared, next: Next) -> Option<JobRecord> {
    let id = match next {
        Next::Claimed(claim) => {
            match &claim.taken_from {
                Some(old) => tracing::info!(
                    attempt = claim.job.attempts,
                    from = %old,
                    "job taken over after its replica's lease expired"
                ),
                None => tracing::info!(attempt = claim.job.attempts, "job started"),
            }
            return Some(claim.job);
        }
        Next::Queued(id) => id,
    };
    let id = id.as_str();
    let job = match shared.store.get(id) {
        Ok(Some(j)) => j,
        Ok(None) => return None, // deleted while waiting
        Err(e) => {
            tracing::error!("cannot load the job: {e}");
            return None;
        }
    };
    if job.state != JobState::Queued {
        return None; // canceled while waiting
    }
    shared.token(id);
    if let Some(why) = shared.storage.replaced() {
        // Its results could not be found after a restart: end it rather than run it.
        fail(shared, id, ErrorCode::StorageError, why, None);
        return None;
    }
    if let Err(e) = record(shared, id, JobState::Running, |_| {
        TransitionUpdate::default()
    }) {
        tracing::info!("not started: {e}");
        return None;
    }
    tracing::info!(attempt = job.attempts + 1, "job started");
    Some(job)
}

/// Run one job to an outcome. Returns false when the runner panicked.
fn run_job(shared: &Shared, runner: &mut dyn JobRunner, next: Next) -> bool {
    let Some(job) = start(shared, next) else {
        return true;
    };
    let id = job.id.as_str();
    let token = shared.token(id);
    let staged = match shared.files.stage(id) {
        Ok(s) => s,
        Err(e) => {
            fail(shared, id, ErrorCode::StorageError, format!("{e:#}"), None);
            shared.files.unstage(id);
            return true;
        }
    };
    let ctx = JobContext {
        id: id.to_string(),
        spec: job.spec.clone(),
        input_dir: staged.input_dir.clone(),
        output_dir: staged.output_dir.clone(),
        checkpoint_path: staged.checkpoint_path.clone(),
    };
    let ctl = Control::new(shared, id, token.clone(), &job.spec, &staged);
    let started = Instant::now();
    let outcome = catch_unwind(AssertUnwindSafe(|| runner.run(&ctx, &ctl)));
    let elapsed = started.elapsed().as_secs_f64();
    let mut healthy = true;
    if !matches!(outcome, Ok(Ok(RunOutcome::Completed { .. }))) && !token.is_cancelled() {
        // Interrupted (shutdown) or failed: the replica that runs it next resumes from here.
        if let Err(e) = shared.files.sync_checkpoint(id, &staged) {
            tracing::warn!("the last checkpoint could not be stored: {e:#}");
        }
    }
    match outcome {
        Ok(Ok(RunOutcome::Completed { files, summary })) => {
            if let Err(e) = shared.files.publish_outputs(id, &staged) {
                tracing::warn!("job finished but its outputs could not be stored: {e:#}");
                fail(
                    shared,
                    id,
                    ErrorCode::StorageError,
                    format!("the outputs could not be stored: {e:#}"),
                    Some(elapsed),
                );
                shared.files.unstage(id);
                return true;
            }
            let update = |_| TransitionUpdate {
                files: Some(files.clone()),
                summary: Some(summary.clone()),
                ..Default::default()
            };
            match record(shared, id, JobState::Succeeded, update) {
                Ok(_) => {
                    shared.metrics.job_finished(JobState::Succeeded);
                    shared.metrics.job_ran(JobState::Succeeded, elapsed);
                    tracing::info!(seconds = elapsed, "job succeeded");
                }
                // Canceled at the last moment: the cancel won, the outputs stay unlisted.
                Err(e) => tracing::info!("finished but not recorded as succeeded: {e}"),
            }
        }
        Ok(Ok(RunOutcome::Canceled)) => stopped(shared, id, &token, elapsed),
        Ok(Err(e)) => {
            if token.is_cancelled() || shared.shutdown.is_cancelled() {
                // The error is most likely the interruption itself.
                stopped(shared, id, &token, elapsed);
            } else {
                tracing::warn!(fault = e.kind(), "job failed: {e}");
                fail(shared, id, e.code(), e.to_string(), Some(elapsed));
            }
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            tracing::error!("the runner panicked: {what}");
            fail(
                shared,
                id,
                ErrorCode::InternalError,
                format!("the engine crashed on this job ({what})"),
                Some(elapsed),
            );
            healthy = false;
        }
    }
    shared.files.unstage(id);
    healthy
}

/// The runner stopped early: a user cancel (already recorded), or a shutdown (back to queued,
/// to resume from the checkpoint at the next start).
fn stopped(shared: &Shared, id: &str, token: &CancellationToken, seconds: f64) {
    if token.is_cancelled() {
        // Counted as canceled by the cancel itself.
        shared.metrics.job_ran(JobState::Canceled, seconds);
        tracing::info!("job canceled");
        return;
    }
    if shared.shutdown.is_cancelled() {
        let reason = Some(
            "the server is shutting down; the job resumes from its checkpoint at the next start"
                .into(),
        );
        if let Err(e) = shared.store.transition(
            id,
            JobState::Queued,
            TransitionUpdate {
                reason,
                ..Default::default()
            },
        ) {
            // Still `running` in the database: re-queued at the next start all the same.
            tracing::warn!("could not re-queue the interrupted job: {e}");
        } else {
            tracing::info!("job interrupted by shutdown, re-queued");
        }
        return;
    }
    // The runner gave up by itself without being asked: record that as a cancel.
    let reason = Some("the engine stopped the job".into());
    let ended = shared.store.transition(
        id,
        JobState::Canceled,
        TransitionUpdate {
            reason,
            ..Default::default()
        },
    );
    if ended.is_ok() {
        shared.metrics.job_finished(JobState::Canceled);
        shared.metrics.job_ran(JobState::Canceled, seconds);
    }
}

/// Record the job as failed. When storage refuses the first attempt, the failure is recorded
/// as `storage_error` once storage works again (the original message kept).
/// `seconds`: how long the runner ran, when it did.
fn fail(shared: &Shared, id: &str, code: ErrorCode, message: String, seconds: Option<f64>) {
    let update = |retried: bool| {
        let error = if retried && code != ErrorCode::StorageError {
            JobError::new(
                ErrorCode::StorageError,
                &format!("the job failed and storage failed while recording it: {message}"),
            )
        } else {
            JobError::new(code, &message)
        };
        TransitionUpdate {
            error: Some(error),
            ..Default::default()
        }
    };
    match record(shared, id, JobState::Failed, update) {
        Ok(()) => {
            shared.metrics.job_finished(JobState::Failed);
            if let Some(s) = seconds {
                shared.metrics.job_ran(JobState::Failed, s);
            }
        }
        // Canceled or deleted meanwhile: their own outcome stands.
        Err(e) => tracing::info!("failure not recorded: {e}"),
    }
}

/// Store a state change, retrying while the database cannot be written, so that no outcome is
/// lost to a full or read-only disk and every job ends (and its stream gets `end`). Meanwhile
/// the fault shows in `/ready` and new jobs are refused. `update(retried)` builds the change;
/// `retried` is true once an attempt failed. `Err` when the store refuses the change (the job
/// was canceled or deleted) and at shutdown (the job stays `running` and is re-queued at the
/// next start).
fn record(
    shared: &Shared,
    id: &str,
    to: JobState,
    update: impl Fn(bool) -> TransitionUpdate,
) -> Result<(), StoreError> {
    let mut pause = Duration::from_millis(20);
    let mut retried = false;
    loop {
        match shared.store.transition(id, to, update(retried)) {
            Ok(_) => {
                shared.storage.write_worked();
                if retried {
                    tracing::info!("recorded as {to} after storage recovered");
                }
                return Ok(());
            }
            Err(StoreError::Db(e)) => {
                shared
                    .storage
                    .write_failed(format!("job outcomes cannot be stored: {e:#}"));
                if !retried {
                    tracing::error!(
                        "cannot record the job as {to}: {e:#}; retrying until storage works"
                    );
                }
                retried = true;
                if shared.shutdown.is_cancelled() {
                    tracing::warn!("shutting down with the job's outcome unrecorded; it resumes at the next start");
                    return Err(StoreError::Db(e));
                }
                std::thread::sleep(pause);
                pause = (pause * 2).min(RECORD_RETRY_MAX);
            }
            Err(e) => return Err(e),
        }
    }
}

/// The `JobControl` handed to the runner: cancellation, throttled progress with an ETA, previews.
struct Control<'a> {
    shared: &'a Shared,
    id: &'a str,
    token: CancellationToken,
    staged: &'a Staged,
    /// Iterations of each phase planned by the spec, to estimate the phases still to come.
    plan: Vec<(Phase, u32)>,
    clock: Mutex<Clock>,
}

struct Clock {
    last_write: Option<Instant>,
    phase: Option<Phase>,
    /// When the current phase was first seen, and at which iteration (a resumed job starts
    /// mid-phase), for the iteration rate.
    phase_start: (Instant, u32),
    seconds_per_iteration: Option<f64>,
    /// The last report's phase, iteration and time, for the step-duration histogram.
    last_step: Option<(Phase, u32, Instant)>,
}

impl<'a> Control<'a> {
    fn new(
        shared: &'a Shared,
        id: &'a str,
        token: CancellationToken,
        spec: &ResolvedSpec,
        staged: &'a Staged,
    ) -> Self {
        let mut plan = Vec::new();
        if spec.prior == PriorKind::Gan {
            plan.push((Phase::Projection, spec.projection.iterations));
        }
        plan.push((Phase::Transfer, spec.transfer.iterations));
        if let Some(r) = spec.refine {
            plan.push((Phase::Refine, r.iterations));
        }
        let clock = Clock {
            last_write: None,
            phase: None,
            phase_start: (Instant::now(), 0),
            seconds_per_iteration: None,
            last_step: None,
        };
        Control {
            shared,
            id,
            token,
            staged,
            plan,
            clock: Mutex::new(clock),
        }
    }

    fn eta(&self, clock: &Clock, p: &Progress) -> Option<f64> {
        let rate = clock.seconds_per_iteration?;
        let later: u32 = match self.plan.iter().position(|(ph, _)| *ph == p.phase) {
            Some(i) => self.plan[i + 1..].iter().map(|(_, n)| n).sum(),
            None => 0,
        };
        let remaining = p.total.saturating_sub(p.iteration) as f64 + later as f64;
        Some((rate * remaining * 10.0).round() / 10.0)
    }
}

impl JobControl for Control<'_> {
    fn is_canceled(&self) -> bool {
        self.token.is_cancelled() || self.shared.shutdown.is_cancelled()
    }

    fn progress(&self, p: &Progress) {
        let now = Instant::now();
        let mut c = self.clock.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((phase, iteration, at)) = c.last_step {
            if phase == p.phase && p.iteration > iteration {
                let steps = p.iteration - iteration;
                let each = now.duration_since(at).as_secs_f64() / steps as f64;
                for _ in 0..steps.min(16) {
                    self.shared.metrics.step(p.phase.as_str(), each);
                }
            }
        }
        c.last_step = Some((p.phase, p.iteration, now));
        let phase_changed = c.phase != Some(p.phase);
        if phase_changed {
            c.phase = Some(p.phase);
            c.phase_start = (now, p.iteration);
            // Until the new phase has a rate of its own, the last phase's is the estimate
            // (the steps of every phase cost about the same at one resolution).
        } else if p.iteration > c.phase_start.1 {
            let secs = now.duration_since(c.phase_start.0).as_secs_f64();
            c.seconds_per_iteration = Some(secs / (p.iteration - c.phase_start.1) as f64);
        }
        // Phase boundaries are always reported; in between, at most one write per interval.
        let due = c
            .last_write
            .is_none_or(|t| now.duration_since(t) >= PROGRESS_INTERVAL);
        if !(phase_changed || p.iteration >= p.total || due) {
            return;
        }
        c.last_write = Some(now);
        let eta = self.eta(&c, p);
        drop(c);
        // A failing disk is reported once (and in /ready), not at every progress report.
        match self.shared.store.progress(self.id, p, eta, true) {
            Ok(true) => self.shared.storage.write_worked(),
            Ok(false) => {
                // Canceled, or (shared store) taken over by another replica: stop here, and
                // leave the job's files to whoever holds it now.
                self.shared.storage.write_worked();
                self.token.cancel();
                return;
            }
            Err(e) => self
                .shared
                .storage
                .write_failed(format!("progress cannot be stored: {e:#}")),
        }
        // With an object store, the checkpoint written since the last report goes up now.
        if let Err(e) = self.shared.files.sync_checkpoint(self.id, self.staged) {
            tracing::warn!("checkpoint not stored: {e:#}");
        }
    }

    fn preview_ready(&self, file: &str) {
        if let Err(e) = self.shared.files.publish(self.id, self.staged, file) {
            tracing::warn!("preview not stored: {e:#}");
            return;
        }
        let data = json!({"file": file, "url": format!("/jobs/{}/files/{}", self.id, file)});
        if let Err(e) = self
            .shared
            .store
            .event_if_running(self.id, EventKind::Preview, data)
        {
            tracing::warn!("preview event not recorded: {e}");
        }
    }
}
