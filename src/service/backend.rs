//! Where the jobs live: the embedded backend (SQLite and the data folder, one server) or the
//! shared one (PostgreSQL and an object store, replicas), each as its store, queue, files and
//! storage health.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::bridge::Bridge;
use super::files::JobFiles;
use super::layout::{DataLayout, DataLock};
use super::queue::{JobQueue, Queue, SharedQueue};
use super::storage_health::StorageHealth;
use super::store::{JobStore, PgStore, SqliteStore};

/// The shared store: jobs, events and the queue in PostgreSQL, files in an object store.
#[derive(Debug, Clone)]
pub struct ClusterConfig {
    /// `postgres://user:password@host:port/database`
    pub database_url: String,
    /// Where job files go: an object store URL or a folder that every replica sees.
    pub files: String,
    /// This replica's name, unique among the replicas; it holds the leases of the jobs it runs.
    pub replica: String,
    /// How long a running job stays this replica's without a heartbeat; after that any
    /// replica takes it over.
    pub lease: Duration,
}

/// Where the jobs live, chosen by the program (`cli/`) and given to `JobService::start`: one
/// server's SQLite database and data folder (`embedded`), or PostgreSQL and an object store
/// that replicas share (`shared`).
pub struct Backend {
    pub(crate) data_lock: Option<DataLock>,
    pub(crate) store: Arc<dyn JobStore>,
    pub(crate) queue: Queue,
    pub(crate) files: JobFiles,
    pub(crate) storage: StorageHealth,
    pub(crate) replica: Option<String>,
}

impl Backend {
    /// SQLite and the files in the data folder, the queue in the process.
    pub fn embedded(data_dir: &Path, queue_capacity: usize) -> anyhow::Result<Backend> {
        let layout = DataLayout::create(data_dir)
            .with_context(|| format!("creating the data directory {}", data_dir.display()))?;
        let data_lock = layout.lock()?;
        let store = SqliteStore::open(&layout.database())?;
        let storage = StorageHealth::new(&[layout.root().to_path_buf(), layout.database()])
            .context("reading the identity of the data directory")?;
        Ok(Backend {
            data_lock: Some(data_lock),
            store: Arc::new(store),
            queue: Queue::Local(JobQueue::new(queue_capacity.max(1))),
            files: JobFiles::Folder(layout),
            storage,
            replica: None,
        })
    }

    /// PostgreSQL and an object store; the data folder holds only this replica's cache.
    pub fn shared(
        data_dir: &Path,
        c: &ClusterConfig,
        queue_capacity: usize,
    ) -> anyhow::Result<Backend> {
        let cache_dir = data_dir.join("cache").join(&c.replica);
        // What an earlier life of this replica staged is stale: jobs are staged afresh.
        let _ = std::fs::remove_dir_all(cache_dir.join("jobs"));
        let cache = DataLayout::create(&cache_dir)
            .with_context(|| format!("creating the cache directory {}", cache_dir.display()))?;
        let bridge = Arc::new(Bridge::new("mt-store")?);
        let pg = PgStore::open(&c.database_url, &c.replica, c.lease, bridge.clone())?;
        let objects = super::files::open_object_store(&c.files)?;
        let storage = StorageHealth::new(&[cache.root().to_path_buf()])
            .context("reading the identity of the cache directory")?;
        Ok(Backend {
            data_lock: None,
            store: pg.clone(),
            queue: Queue::Shared(SharedQueue::new(pg, queue_capacity.max(1))),
            files: JobFiles::objects(objects, cache, bridge),
            storage,
            replica: Some(c.replica.clone()),
        })
    }
}
