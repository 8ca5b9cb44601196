//! The job service: submit, cancel, delete, recovery at startup, retention sweeps and shutdown, over the store, queue and workers.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::intake::ValidatedJob;
use super::layout::DataLayout;
use super::metrics::{Gauges, Metrics};
use super::queue::JobQueue;
use super::state::JobState;
use super::storage::StorageHealth;
use super::store::{now_ms, Idempotency, Inserted, JobRecord, Store, StoreError, TransitionUpdate};
use super::webhook::{self, WebhookConfig, Webhooks};
use super::worker::{self, WorkerStatus};
use crate::job::RunnerFactory;

#[derive(Debug, Clone)]
pub struct ServiceConfig {
    pub data_dir: PathBuf,
    pub workers: usize,
    pub queue_capacity: usize,
    /// Finished jobs older than this are deleted; `None` keeps them forever.
    pub job_ttl: Option<Duration>,
    /// Seconds a client is told to wait when the queue is full.
    pub retry_after_secs: u64,
    /// How long deleting a just-canceled job waits for its runner to stop (it checks every
    /// iteration) before answering "still stopping".
    pub stop_wait: Duration,
    pub webhooks: WebhookConfig,
}

/// Everything the service shares with its worker threads.
pub(crate) struct Shared {
    pub store: Store,
    pub queue: JobQueue,
    pub layout: DataLayout,
    /// Cancellation of queued and running jobs, by id.
    tokens: Mutex<HashMap<String, CancellationToken>>,
    /// Set once at shutdown: running jobs stop at their next iteration and go back to queued.
    pub shutdown: CancellationToken,
    pub health: watch::Sender<Vec<WorkerStatus>>,
    pub storage: StorageHealth,
    pub metrics: Metrics,
    pub webhooks: Webhooks,
}

impl Shared {
    pub fn token(&self, id: &str) -> CancellationToken {
        self.tokens
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(id.to_string())
            .or_default()
            .clone()
    }

    /// Whether a worker may still be working on the job (it holds a token until it lets go).
    pub fn is_active(&self, id: &str) -> bool {
        self.tokens
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .contains_key(id)
    }

    pub fn forget_token(&self, id: &str) {
        self.tokens
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("no job with id `{0}`")]
    NotFound(String),
    #[error("the queue is full ({capacity} jobs waiting); retry in {retry_after_secs} s")]
    QueueFull {
        capacity: usize,
        retry_after_secs: u64,
    },
    #[error("the job is {0}, not finished yet")]
    NotFinished(JobState),
    #[error("the job is already {0}")]
    AlreadyFinished(JobState),
    #[error("the job was canceled and its worker is still stopping; retry in a moment")]
    Stopping,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("storage: {0:#}")]
    Storage(anyhow::Error),
    #[error("{0}")]
    StorageUnavailable(String),
    #[error("the Idempotency-Key `{key}` was used for another request (job {job_id}); send a new key for a new job")]
    IdempotencyKeyReused { key: String, job_id: String },
}

/// The span of every log line about one job: its id is on each of them (`job{id=...}` in text
/// logs, `span.id` in JSON logs).
pub fn job_span(id: &str) -> tracing::Span {
    tracing::info_span!("job", id = %id)
}

/// What a submission under an idempotency key gave.
#[derive(Debug, Clone)]
pub struct Submitted {
    pub job: JobRecord,
    /// The key had been used before with the same request: `job` is that earlier job.
    pub replayed: bool,
}

/// `existing`, if it was stored with the request digest `idem` carries; the 409 otherwise.
fn replay(
    existing: JobRecord,
    digest: &str,
    idem: &Idempotency,
) -> Result<Submitted, ServiceError> {
    if digest == idem.request_sha256 {
        Ok(Submitted {
            job: existing,
            replayed: true,
        })
    } else {
        Err(ServiceError::IdempotencyKeyReused {
            key: idem.key.clone(),
            job_id: existing.id,
        })
    }
}

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(id) => ServiceError::NotFound(id),
            StoreError::Illegal(t) => ServiceError::AlreadyFinished(t.from),
            StoreError::Db(e) => ServiceError::Storage(e),
        }
    }
}

pub struct JobService {
    shared: Arc<Shared>,
    cfg: ServiceConfig,
    workers: Mutex<Vec<JoinHandle<()>>>,
}

impl JobService {
    /// Open the data directory, re-queue what was queued or running at the last stop, and start
    /// the workers (each builds its runner with `factory`).
    pub fn start(cfg: ServiceConfig, factory: RunnerFactory) -> anyhow::Result<Arc<JobService>> {
        let layout = DataLayout::create(&cfg.data_dir)
            .with_context(|| format!("creating the data directory {}", cfg.data_dir.display()))?;
        let store = Store::open(&layout.database())?;
        let storage = StorageHealth::new(&[layout.root().to_path_buf(), layout.database()])
            .context("reading the identity of the data directory")?;
        let workers = cfg.workers.max(1);
        let shared = Arc::new(Shared {
            store,
            queue: JobQueue::new(cfg.queue_capacity.max(1)),
            layout,
            tokens: Mutex::new(HashMap::new()),
            shutdown: CancellationToken::new(),
            health: watch::channel(vec![WorkerStatus::Starting; workers]).0,
            storage,
            metrics: Metrics::default(),
            webhooks: Webhooks::new(cfg.webhooks.clone())?,
        });
        let recovered = shared
            .store
            .recover()
            .map_err(|e| anyhow::anyhow!("recovering jobs: {e}"))?;
        if !recovered.is_empty() {
            tracing::info!(
                jobs = recovered.len(),
                "re-queued jobs from the previous run"
            );
        }
        for id in recovered {
            // Deliveries resume after the last event whose delivery was recorded as done.
            webhook::follow(&shared, &id);
            shared.queue.push_unbounded(id);
        }
        let mut handles = Vec::new();
        for i in 0..workers {
            handles.push(
                worker::spawn(i, shared.clone(), factory.clone())
                    .context("starting a worker thread")?,
            );
        }
        Ok(Arc::new(JobService {
            shared,
            cfg,
            workers: Mutex::new(handles),
        }))
    }

    pub fn store(&self) -> &Store {
        &self.shared.store
    }

    pub fn layout(&self) -> &DataLayout {
        &self.shared.layout
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// Worker statuses, updated as they change.
    pub fn health(&self) -> watch::Receiver<Vec<WorkerStatus>> {
        self.shared.health.subscribe()
    }

    /// The webhook settings (the API checks a job's target with them before it is queued).
    pub fn webhooks(&self) -> &WebhookConfig {
        &self.shared.webhooks.config
    }

    /// Counters and histograms since the start.
    pub fn metrics(&self) -> &Metrics {
        &self.shared.metrics
    }

    /// The live values of `/metrics`: jobs waiting, jobs running, workers.
    pub fn gauges(&self) -> Gauges {
        let health = self.shared.health.borrow();
        Gauges {
            queue_depth: self.shared.queue.len(),
            running: health
                .iter()
                .filter(|w| matches!(w, WorkerStatus::Busy { .. }))
                .count(),
            workers: health.len(),
        }
    }

    /// Place (0 = next) of a queued job.
    pub fn queue_position(&self, id: &str) -> Option<usize> {
        self.shared.queue.position(id)
    }

    /// Cancelled when the service shuts down (long-lived streams end on it).
    pub fn shutdown_signal(&self) -> CancellationToken {
        self.shared.shutdown.clone()
    }

    /// Why storage cannot keep jobs right now (folder or database replaced, writes failing).
    /// Checks the identity of the folder and database first (two `stat`s).
    pub fn storage_problem(&self) -> Option<String> {
        self.shared.storage.check_identity();
        self.shared.storage.problem()
    }

    /// Check the data folder every `interval` until shutdown, so `/ready` notices a replaced
    /// folder without waiting for a submission.
    pub async fn run_storage_watch(self: Arc<Self>, interval: Duration) {
        loop {
            tokio::select! {
                _ = self.shared.shutdown.cancelled() => return,
                _ = tokio::time::sleep(interval) => {}
            }
            self.shared.storage.check_identity();
        }
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shared.shutdown.is_cancelled()
    }

    /// Store a validated submission and queue it. Blocking (writes files): call off the runtime.
    pub fn submit(&self, job: ValidatedJob) -> Result<JobRecord, ServiceError> {
        self.submit_as(job, None)
    }

    /// `submit` for the API key named `owner`: only it (and admin keys) will see the job.
    pub fn submit_as(
        &self,
        job: ValidatedJob,
        owner: Option<&str>,
    ) -> Result<JobRecord, ServiceError> {
        self.submit_with(job, owner, None).map(|s| s.job)
    }

    /// The job `owner` already submitted under `idem`'s key: `Ok(Some)` when the request was the
    /// same, the 409 error when it was not, `Ok(None)` when the key is new (or its job deleted).
    pub fn find_submitted(
        &self,
        owner: Option<&str>,
        idem: &Idempotency,
    ) -> Result<Option<Submitted>, ServiceError> {
        match self.shared.store.find_idempotent(owner, &idem.key)? {
            Some((job, digest)) => replay(job, &digest, idem).map(Some),
            None => Ok(None),
        }
    }

    /// `submit_as`, optionally under an idempotency key: a key `owner` used before gives its
    /// job back (same request) or `IdempotencyKeyReused` (another request), and queues nothing.
    pub fn submit_with(
        &self,
        job: ValidatedJob,
        owner: Option<&str>,
        idem: Option<&Idempotency>,
    ) -> Result<Submitted, ServiceError> {
        if let Some(idem) = idem {
            if let Some(done) = self.find_submitted(owner, idem)? {
                return Ok(done);
            }
        }
        if self.is_shutting_down() {
            return Err(ServiceError::ShuttingDown);
        }
        // Accepting a job that storage cannot keep would lose it at the next restart.
        if let Some(why) = self.storage_problem() {
            return Err(ServiceError::StorageUnavailable(why));
        }
        // Reserve first, so a full queue costs nothing and two racing submissions cannot both
        // take the last place.
        let slot = self
            .shared
            .queue
            .reserve()
            .map_err(|f| ServiceError::QueueFull {
                capacity: f.capacity,
                retry_after_secs: self.cfg.retry_after_secs,
            })?;
        let id = uuid::Uuid::new_v4().to_string();
        let inputs = self.shared.layout.inputs(&id);
        let write = || -> std::io::Result<()> {
            std::fs::create_dir_all(&inputs)?;
            std::fs::create_dir_all(self.shared.layout.outputs(&id))?;
            for (name, bytes) in &job.inputs {
                std::fs::write(inputs.join(name), bytes)?;
            }
            Ok(())
        };
        if let Err(e) = write() {
            let _ = std::fs::remove_dir_all(self.shared.layout.job_dir(&id));
            return Err(ServiceError::StorageUnavailable(format!(
                "the uploads could not be stored ({}); retry later",
                e.kind()
            )));
        }
        let inserted = match idem {
            Some(idem) => self
                .shared
                .store
                .insert_idempotent(&id, &job.spec, owner, idem),
            None => self
                .shared
                .store
                .insert(&id, &job.spec, owner)
                .map(Inserted::New),
        };
        let rec = match inserted {
            Ok(Inserted::New(r)) => r,
            // A racing submission with the same key stored its job first.
            Ok(Inserted::Existing {
                job: existing,
                request_sha256,
            }) => {
                let _ = std::fs::remove_dir_all(self.shared.layout.job_dir(&id));
                return replay(
                    existing,
                    &request_sha256,
                    idem.expect("only keyed inserts find one"),
                );
            }
            Err(e) => {
                let _ = std::fs::remove_dir_all(self.shared.layout.job_dir(&id));
                if let StoreError::Db(e) = &e {
                    self.shared
                        .storage
                        .write_failed(format!("the job database cannot be written: {e:#}"));
                    return Err(ServiceError::StorageUnavailable(
                        "the job database cannot be written; retry later".into(),
                    ));
                }
                return Err(e.into());
            }
        };
        self.shared.storage.write_worked();
        if rec.spec.webhook.is_some() {
            webhook::follow(&self.shared, &id);
        }
        slot.push(id.clone());
        job_span(&id).in_scope(|| tracing::info!("job queued"));
        Ok(Submitted {
            job: rec,
            replayed: false,
        })
    }

    /// Cancel a queued or running job: recorded as canceled first, then the work is stopped (a
    /// running job notices within one iteration), so a client never sees it run on.
    pub fn cancel(&self, id: &str) -> Result<JobRecord, ServiceError> {
        let rec = self.shared.store.transition(
            id,
            JobState::Canceled,
            TransitionUpdate {
                reason: Some("canceled by request".into()),
                ..Default::default()
            },
        )?;
        self.shared.metrics.job_finished(JobState::Canceled);
        self.shared.token(id).cancel();
        if self.shared.queue.remove(id) {
            self.shared.forget_token(id);
        }
        job_span(id).in_scope(|| tracing::info!("job canceled"));
        Ok(rec)
    }

    /// Remove a finished job, its events and its files. Blocking: call off the runtime.
    pub fn delete(&self, id: &str) -> Result<(), ServiceError> {
        let job = self
            .shared
            .store
            .get(id)?
            .ok_or_else(|| ServiceError::NotFound(id.into()))?;
        if !job.state.is_terminal() {
            return Err(ServiceError::NotFinished(job.state));
        }
        // A canceled job is terminal at once, but its runner may still be writing files: give
        // it the time of an iteration or so to let go.
        if job.state == JobState::Canceled {
            let deadline = Instant::now() + self.cfg.stop_wait;
            while self.shared.is_active(id) {
                if Instant::now() >= deadline {
                    return Err(ServiceError::Stopping);
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        self.shared.store.delete(id)?;
        self.remove_files(id);
        Ok(())
    }

    fn remove_files(&self, id: &str) {
        let dir = self.shared.layout.job_dir(id);
        if let Err(e) = std::fs::remove_dir_all(&dir) {
            if e.kind() != std::io::ErrorKind::NotFound {
                job_span(id).in_scope(|| tracing::warn!("could not remove {}: {e}", dir.display()));
            }
        }
    }

    /// Delete finished jobs past their TTL, and job directories the database does not know
    /// (left by a crash between writing inputs and recording the job). Returns how many jobs
    /// were deleted. Blocking.
    pub fn sweep(&self) -> Result<usize, ServiceError> {
        let mut n = 0;
        if let Some(ttl) = self.cfg.job_ttl {
            let before = now_ms() - ttl.as_millis() as i64;
            for id in self.shared.store.expired(before)? {
                self.shared.store.delete(&id)?;
                self.remove_files(&id);
                n += 1;
            }
        }
        if let Ok(entries) = std::fs::read_dir(self.shared.layout.jobs_dir()) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().to_string();
                let old = entry
                    .metadata()
                    .and_then(|m| m.modified())
                    .map(|t| t.elapsed().unwrap_or_default() > Duration::from_secs(3600))
                    .unwrap_or(false);
                if old && self.shared.store.get(&name)?.is_none() {
                    tracing::info!("removing orphaned job directory {name}");
                    let _ = std::fs::remove_dir_all(entry.path());
                }
            }
        }
        if n > 0 {
            tracing::info!(jobs = n, "deleted expired jobs");
        }
        Ok(n)
    }

    /// Run `sweep` every `interval` until shutdown.
    pub async fn run_sweeper(self: Arc<Self>, interval: Duration) {
        loop {
            tokio::select! {
                _ = self.shared.shutdown.cancelled() => return,
                _ = tokio::time::sleep(interval) => {}
            }
            let svc = self.clone();
            match tokio::task::spawn_blocking(move || svc.sweep()).await {
                Ok(Err(e)) => tracing::warn!("retention sweep failed: {e}"),
                Err(e) => tracing::warn!("retention sweep panicked: {e}"),
                Ok(Ok(_)) => {}
            }
        }
    }

    /// Stop handing out jobs, interrupt running ones and end event streams; returns at once.
    pub fn begin_shutdown(&self) {
        self.shared.shutdown.cancel();
        self.shared.queue.close();
    }

    /// Stop taking jobs and ask running ones to stop (they go back to queued and resume at the
    /// next start). Waits up to `grace` for the workers; returns whether they all stopped.
    /// Blocking.
    pub fn shutdown(&self, grace: Duration) -> bool {
        self.begin_shutdown();
        let deadline = Instant::now() + grace;
        let mut handles =
            std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        while Instant::now() < deadline && handles.iter().any(|h| !h.is_finished()) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let all = handles.iter().all(|h| h.is_finished());
        for h in handles.drain(..).filter(|h| h.is_finished()) {
            let _ = h.join();
        }
        all
    }
}

impl Drop for JobService {
    fn drop(&mut self) {
        // Let worker threads end when the service goes away (tests start many services).
        self.shared.shutdown.cancel();
        self.shared.queue.close();
    }
}
