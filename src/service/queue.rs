//! The queue of jobs waiting for a worker; workers block on it from their own threads. With the
//! embedded store it is a bounded queue of ids in the process; with the shared store it is the
//! database's queued jobs, claimed under a lease (`service/store/pg/`).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use super::storage_health::StorageHealth;
use super::store::pg::Claim;
use super::store::PgStore;

struct Inner {
    items: VecDeque<String>,
    /// Slots promised to submissions that are still writing their inputs.
    reserved: usize,
    closed: bool,
}

/// FIFO of queued job ids. `capacity` bounds new submissions only: jobs recovered at startup are
/// always accepted, because losing them would be worse than a long queue.
pub struct JobQueue {
    inner: Mutex<Inner>,
    ready: Condvar,
    capacity: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the queue is full ({capacity} jobs waiting)")]
pub struct QueueFull {
    pub capacity: usize,
}

/// A place in the queue held while a submission stores its inputs; released if dropped unused,
/// so a failed submission never leaks capacity.
pub struct Slot<'a> {
    queue: &'a JobQueue,
    used: bool,
}

impl Slot<'_> {
    pub fn push(mut self, id: String) {
        self.used = true;
        let mut g = self.queue.lock();
        g.reserved -= 1;
        g.items.push_back(id);
        drop(g);
        self.queue.ready.notify_one();
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        if !self.used {
            self.queue.lock().reserved -= 1;
        }
    }
}

impl JobQueue {
    pub fn new(capacity: usize) -> JobQueue {
        JobQueue {
            inner: Mutex::new(Inner {
                items: VecDeque::new(),
                reserved: 0,
                closed: false,
            }),
            ready: Condvar::new(),
            capacity,
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Hold a place for a new job, or say the queue is full.
    pub fn reserve(&self) -> Result<Slot<'_>, QueueFull> {
        let mut g = self.lock();
        if g.items.len() + g.reserved >= self.capacity {
            return Err(QueueFull {
                capacity: self.capacity,
            });
        }
        g.reserved += 1;
        Ok(Slot {
            queue: self,
            used: false,
        })
    }

    /// Enqueue without the capacity check (recovery after a restart).
    pub fn push_unbounded(&self, id: String) {
        self.lock().items.push_back(id);
        self.ready.notify_one();
    }

    /// Take a queued job out (it was canceled), freeing its place.
    pub fn remove(&self, id: &str) -> bool {
        let mut g = self.lock();
        let before = g.items.len();
        g.items.retain(|x| x != id);
        before != g.items.len()
    }

    /// Block until a job is available; `None` once the queue is closed.
    pub fn pop(&self) -> Option<String> {
        let mut g = self.lock();
        loop {
            if g.closed {
                return None;
            }
            if let Some(id) = g.items.pop_front() {
                return Some(id);
            }
            g = self.ready.wait(g).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Wake every waiting worker and make `pop` return `None` from now on. Waiting ids stay in
    /// the database as queued and are recovered by the next start.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Position (0 = next) of a waiting job.
    pub fn position(&self, id: &str) -> Option<usize> {
        self.lock().items.iter().position(|x| x == id)
    }
}

/// The queue the service and its workers use.
pub(crate) enum Queue {
    Local(JobQueue),
    Shared(SharedQueue),
}

/// What a worker takes off the queue.
pub(crate) enum Next {
    /// A queued job's id (the worker starts it).
    Queued(String),
    /// A job already claimed for this replica and running under its lease.
    Claimed(Box<Claim>),
}

/// A place held for a new submission.
pub(crate) enum Reservation<'a> {
    Local(Slot<'a>),
    /// The database counts the job once it is inserted; its insert wakes the workers.
    Shared,
}

impl Reservation<'_> {
    pub fn push(self, id: String) {
        if let Reservation::Local(slot) = self {
            slot.push(id);
        }
    }
}

/// The shared store's queued jobs, claimed by this replica's workers.
pub(crate) struct SharedQueue {
    store: Arc<PgStore>,
    capacity: usize,
    closed: AtomicBool,
    /// How often an idle worker looks for work without a notification (expired leases
    /// notify nobody).
    poll: Duration,
}

impl SharedQueue {
    pub fn new(store: Arc<PgStore>, capacity: usize) -> SharedQueue {
        let poll = (store.lease() / 4).clamp(Duration::from_millis(100), Duration::from_secs(1));
        SharedQueue {
            store,
            capacity,
            closed: AtomicBool::new(false),
            poll,
        }
    }

    pub fn store(&self) -> &Arc<PgStore> {
        &self.store
    }
}

impl Queue {
    /// Hold a place for a new job, or say the queue is full (with the shared store, counted
    /// over every replica's submissions).
    pub fn reserve(&self) -> Result<Reservation<'_>, QueueFull> {
        match self {
            Queue::Local(q) => q.reserve().map(Reservation::Local),
            Queue::Shared(q) => match q.store.queued() {
                Ok(n) if n >= q.capacity => Err(QueueFull {
                    capacity: q.capacity,
                }),
                // A database that cannot count will refuse the insert too, with its own error.
                _ => Ok(Reservation::Shared),
            },
        }
    }

    pub fn push_unbounded(&self, id: String) {
        if let Queue::Local(q) = self {
            q.push_unbounded(id);
        }
    }

    /// Take a queued job out (it was canceled). The shared queue needs nothing: a canceled
    /// job is no longer `queued` in the database.
    pub fn remove(&self, id: &str) -> bool {
        match self {
            Queue::Local(q) => q.remove(id),
            Queue::Shared(_) => false,
        }
    }

    /// Jobs waiting (with the shared store: for any replica; 0 when the database cannot say).
    pub fn len(&self) -> usize {
        match self {
            Queue::Local(q) => q.len(),
            Queue::Shared(q) => q.store.queued().unwrap_or(0),
        }
    }

    pub fn position(&self, id: &str) -> Option<usize> {
        match self {
            Queue::Local(q) => q.position(id),
            Queue::Shared(q) => q.store.position(id).ok().flatten(),
        }
    }

    pub fn close(&self) {
        match self {
            Queue::Local(q) => q.close(),
            Queue::Shared(q) => {
                q.closed.store(true, Ordering::SeqCst);
                q.store.bell().ring();
            }
        }
    }

    /// Block until there is a job for this worker; `None` once the queue is closed.
    pub fn next(&self, storage: &StorageHealth) -> Option<Next> {
        let q = match self {
            Queue::Local(q) => return q.pop().map(Next::Queued),
            Queue::Shared(q) => q,
        };
        loop {
            if q.closed.load(Ordering::SeqCst) {
                return None;
            }
            let seen = q.store.bell().count();
            match q.store.claim() {
                Ok(Some(claim)) => {
                    storage.write_worked();
                    return Some(Next::Claimed(Box::new(claim)));
                }
                Ok(None) => storage.write_worked(),
                Err(e) => storage.write_failed(format!("jobs cannot be claimed: {e:#}")),
            }
            q.store.bell().wait(seen, q.poll);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capacity_counts_reservations_and_dropped_slots_are_released() {
        let q = JobQueue::new(2);
        let a = q.reserve().unwrap();
        let _b = q.reserve().unwrap();
        assert!(q.reserve().is_err());
        drop(a);
        q.reserve().unwrap().push("x".into());
        assert!(q.reserve().is_err());
        q.push_unbounded("recovered".into());
        assert_eq!(q.len(), 2);
        assert!(q.remove("x"));
        assert_eq!(q.pop().as_deref(), Some("recovered"));
        q.close();
        assert_eq!(q.pop(), None);
    }
}
