//! A runtime of its own for the async clients of the shared backend (PostgreSQL, object
//! store), so that the synchronous job system (worker threads, the store's callers in
//! handlers) can wait on them from any thread, inside or outside the server's runtime.

use std::future::Future;

use tokio::runtime::{Handle, Runtime};

pub struct Bridge {
    /// `Option` only so that `Drop` can shut it down without blocking (dropping a runtime
    /// inside another one's async context would panic).
    rt: Option<Runtime>,
}

impl Bridge {
    pub fn new(name: &str) -> std::io::Result<Bridge> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name(name)
            .enable_all()
            .build()?;
        Ok(Bridge { rt: Some(rt) })
    }

    pub fn handle(&self) -> &Handle {
        self.rt
            .as_ref()
            .expect("the bridge runtime lives until drop")
            .handle()
    }

    /// Run `fut` on the bridge's runtime and wait for it here. Blocks the calling thread (like
    /// a SQLite query does), never a runtime: the future runs on the bridge's own threads.
    pub fn wait<T: Send + 'static>(&self, fut: impl Future<Output = T> + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        self.handle().spawn(async move {
            let _ = tx.send(fut.await);
        });
        rx.recv()
            .expect("a bridge task ended without an answer (it panicked)")
    }

    /// Run `fut` on the bridge's runtime and await it from another runtime.
    pub async fn run<T: Send + 'static>(
        &self,
        fut: impl Future<Output = T> + Send + 'static,
    ) -> anyhow::Result<T> {
        self.handle()
            .spawn(fut)
            .await
            .map_err(|e| anyhow::anyhow!("a storage task failed: {e}"))
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}
