//! What the service shares with its worker threads and background tasks: the backend's parts
//! (store, queue, files), the cancellation tokens of the jobs this process works on, the
//! workers' health, the storage's health, the metrics and the webhook client.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use serde::Serialize;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

use super::files::JobFiles;
use super::metrics::Metrics;
use super::queue::Queue;
use super::storage_health::StorageHealth;
use super::store::JobStore;
use super::webhook::Webhooks;

/// What a worker is doing, published on the service's health watch channel.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "status", rename_all = "lowercase")]
pub enum WorkerStatus {
    /// Building its runner (loading graphs, creating sessions).
    Starting,
    /// Waiting for a job.
    Idle,
    /// Running a job.
    Busy { job_id: String },
    /// Its runner could not be built; the worker takes no jobs.
    Failed { error: String },
    /// Shut down.
    Stopped,
}

impl WorkerStatus {
    /// Whether the worker's runner was built and works.
    pub fn is_ready(&self) -> bool {
        matches!(self, WorkerStatus::Idle | WorkerStatus::Busy { .. })
    }
}

/// Everything the service shares with its worker threads.
pub(crate) struct Shared {
    pub store: Arc<dyn JobStore>,
    pub queue: Queue,
    pub files: JobFiles,
    /// This replica's name with the shared store.
    pub replica: Option<String>,
    /// Cancellation of queued and running jobs, by id.
    tokens: Mutex<HashMap<String, CancellationToken>>,
    /// Set once at shutdown: running jobs stop at their next iteration and go back to queued.
    pub shutdown: CancellationToken,
    pub health: watch::Sender<Vec<WorkerStatus>>,
    pub storage: StorageHealth,
    pub metrics: Metrics,
    pub webhooks: Arc<Webhooks>,
}

impl Shared {
    /// The state of a service starting `workers` workers on these parts.
    pub fn new(
        store: Arc<dyn JobStore>,
        queue: Queue,
        files: JobFiles,
        replica: Option<String>,
        storage: StorageHealth,
        webhooks: Arc<Webhooks>,
        workers: usize,
    ) -> Shared {
        Shared {
            store,
            queue,
            files,
            replica,
            tokens: Mutex::new(HashMap::new()),
            shutdown: CancellationToken::new(),
            health: watch::channel(vec![WorkerStatus::Starting; workers]).0,
            storage,
            metrics: Metrics::default(),
            webhooks,
        }
    }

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

    /// Cancel the job's work here. With the shared store only a job running on this replica
    /// has a token; the others' replicas notice the cancel through their lease.
    pub fn cancel_token(&self, id: &str) {
        match self.queue {
            Queue::Local(_) => self.token(id).cancel(),
            Queue::Shared(_) => {
                if let Some(t) = self
                    .tokens
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .get(id)
                {
                    t.cancel();
                }
            }
        }
    }

    /// Ids of the jobs this process is working on.
    pub fn active(&self) -> Vec<String> {
        self.tokens
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .keys()
            .cloned()
            .collect()
    }

    pub fn forget_token(&self, id: &str) {
        self.tokens
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(id);
    }
}
