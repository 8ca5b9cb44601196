//! The job service: submit, cancel, delete, recovery at startup, retention sweeps and shutdown, over the store, queue and workers.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::files::JobFiles;
use super::intake::ValidatedJob;
use super::layout::{DataLayout, DataLock};
use super::metrics::{Gauges, Metrics};

use super::backend::Backend;
use super::job_span;
use super::queue::Queue;
use super::shared::{Shared, WorkerStatus};
use super::state::JobState;
use super::store::{
    now_ms, Idempotency, Inserted, JobRecord, JobStore, PgStore, StoreError, TransitionUpdate,
};
use super::webhook::{self, WebhookConfig, Webhooks};
use super::worker;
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
    #[error("{0}")]
    Internal(String),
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
            StoreError::LeaseLost(id) => {
                ServiceError::Storage(anyhow::anyhow!("job `{id}` is held by another replica"))
            }
            StoreError::Db(e) => ServiceError::Storage(e),
        }
    }
}

pub struct JobService {
    shared: Arc<Shared>,
    cfg: ServiceConfig,
    workers: Mutex<Vec<JoinHandle<()>>>,
    /// The embedded store's hold on its data folder, let go once the workers have stopped.
    data_lock: Mutex<Option<DataLock>>,
}

impl JobService {
    /// On `backend` (opened by the program: `Backend::embedded` or `Backend::shared`),
    /// re-queue what was queued or running at the last stop and start the workers (each builds
    /// its runner with `factory`).
    pub fn start(
        cfg: ServiceConfig,
        backend: Backend,
        factory: RunnerFactory,
    ) -> anyhow::Result<Arc<JobService>> {
        let workers = cfg.workers.max(1);
        let Backend {
            data_lock,
            store,
            queue,
            files,
            storage,
            replica,
        } = backend;
        let webhooks = Arc::new(Webhooks::new(cfg.webhooks.clone())?);
        let shared = Arc::new(Shared::new(
            store, queue, files, replica, storage, webhooks, workers,
        ));
        // A read-only database would otherwise look ready until the first job fails to be stored.
        shared.store.check_writable().map_err(|e| {
            anyhow::anyhow!(
                "the job database cannot be written ({e}); a server needs a job database it can write (check the data folder's permissions, mount and free space, or the PostgreSQL role)"
            )
        })?;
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
            shared.queue.push_unbounded(id);
        }
        webhook::Dispatcher {
            store: shared.store.clone(),
            hooks: shared.webhooks.clone(),
            shutdown: shared.shutdown.clone(),
            owner: webhook::owner(shared.replica.as_deref()),
        }
        .start()?;
        let mut handles = Vec::new();
        if let Queue::Shared(q) = &shared.queue {
            handles.push(spawn_heartbeat(shared.clone(), q.store().clone())?);
        }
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
            data_lock: Mutex::new(data_lock),
        }))
    }

    pub fn store(&self) -> &dyn JobStore {
        self.shared.store.as_ref()
    }

    /// The local folder of job files: the data folder, or this replica's cache.
    pub fn layout(&self) -> &DataLayout {
        self.shared.files.layout()
    }

    pub fn files(&self) -> &JobFiles {
        &self.shared.files
    }

    /// This replica's name, with the shared store.
    pub fn replica(&self) -> Option<&str> {
        self.shared.replica.as_deref()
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

    /// The live values of `/metrics`: jobs waiting (with the shared store: for any replica),
    /// jobs running here, workers here.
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
    /// The check is the insert's own transaction; `submit_request` asks `find_submitted` first
    /// so that a retry is answered before its images are decoded again.
    pub fn submit_with(
        &self,
        job: ValidatedJob,
        owner: Option<&str>,
        idem: Option<&Idempotency>,
    ) -> Result<Submitted, ServiceError> {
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
        if let Err(e) = self.shared.files.store_inputs(&id, &job.inputs) {
            let _ = self.shared.files.remove(&id);
            let why = match e.downcast_ref::<std::io::Error>() {
                Some(io) => io.kind().to_string(),
                None => format!("{e:#}"),
            };
            return Err(ServiceError::StorageUnavailable(format!(
                "the uploads could not be stored ({why}); retry later"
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
                let _ = self.shared.files.remove(&id);
                return replay(
                    existing,
                    &request_sha256,
                    idem.expect("only keyed inserts find one"),
                );
            }
            Err(e) => {
                let _ = self.shared.files.remove(&id);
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
        self.shared.cancel_token(id);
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
        if let Err(e) = self.shared.files.remove(id) {
            job_span(id).in_scope(|| tracing::warn!("could not remove the job's files: {e:#}"));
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
        if let Ok(entries) = std::fs::read_dir(self.layout().jobs_dir()) {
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
        // Deliveries in flight are made again by the next server (or another replica) at once.
        if let Err(e) = self
            .shared
            .store
            .release_deliveries(&webhook::owner(self.shared.replica.as_deref()))
        {
            tracing::warn!("giving back the webhook deliveries: {e}");
        }
        if all {
            // Nothing of this process writes the folder any more: another server may take it.
            self.data_lock
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .take();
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

/// With the shared store: renew the leases of the jobs this replica runs, a third of a lease
/// apart, and stop the work on a job whose lease was lost (canceled elsewhere, or taken over
/// after this replica failed to renew in time). A replica that cannot renew for a whole lease
/// stops its jobs too: another replica has taken them over by then, and the outcome here could
/// not be recorded anyway. Runs until shutdown, and then until the workers have let go of their
/// jobs (they checkpoint and re-queue them under the lease).
fn spawn_heartbeat(shared: Arc<Shared>, store: Arc<PgStore>) -> anyhow::Result<JoinHandle<()>> {
    let every = store.lease() / 3;
    let handle = std::thread::Builder::new()
        .name("lease-heartbeat".into())
        .spawn(move || {
            let mut renewed = Instant::now();
            let mut failing = false;
            loop {
                let deadline = Instant::now() + every;
                while Instant::now() < deadline {
                    if shared.shutdown.is_cancelled() && shared.active().is_empty() {
                        return;
                    }
                    std::thread::sleep(every.min(Duration::from_millis(50)));
                }
                let lost = match store.renew(shared.active()) {
                    Ok(lost) => {
                        if failing {
                            tracing::info!("leases renewed again");
                            failing = false;
                        }
                        renewed = Instant::now();
                        lost
                    }
                    Err(e) => {
                        if !failing {
                            tracing::error!("cannot renew leases: {e:#}; another replica takes the jobs over if this lasts a lease");
                            failing = true;
                        }
                        if renewed.elapsed() < store.lease() {
                            continue;
                        }
                        shared.active()
                    }
                };
                for id in lost {
                    if shared.is_active(&id) {
                        tracing::warn!(job = %id, "lease lost (canceled, taken over by another replica, or not renewed in time); stopping the work here");
                        shared.cancel_token(&id);
                    }
                }
            }
        })
        .context("starting the lease heartbeat")?;
    Ok(handle)
}
