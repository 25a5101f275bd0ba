//! A synchronous facade for callers without an async runtime (the trainer).

use std::collections::BTreeMap;

use bytes::Bytes;

use crate::checkpoint::{Checkpoint, CheckpointInfo, LatestValid};
use crate::error::{Result, StoreError};
use crate::eval::{EvalIndex, EvalResult};
use crate::manifest::{CheckpointMeta, Manifest};
use crate::retention::{RetentionPolicy, RetentionReport};
use crate::store::{open_store, Store, StoreOptions};

/// A [`Store`] with its own small tokio runtime; every method blocks until done. Calls run
/// on the runtime's threads and the caller waits on a channel, so it also works from a thread
/// that is itself inside another tokio runtime (it blocks that thread).
pub struct BlockingStore {
    store: Store,
    /// Always `Some` until drop.
    runtime: Option<tokio::runtime::Runtime>,
}

impl BlockingStore {
    /// Opens `url` (see [`open_store`]).
    pub fn open(url: &str, options: &StoreOptions) -> Result<Self> {
        let store = open_store(url, options)?;
        Self::new(store)
    }

    /// Wraps an opened store.
    pub fn new(store: Store) -> Result<Self> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("scipad-store")
            .enable_all()
            .build()
            .map_err(|e| StoreError::Open {
                url: store.url().to_string(),
                message: format!("cannot start tokio runtime: {e}"),
            })?;
        Ok(BlockingStore {
            store,
            runtime: Some(runtime),
        })
    }

    /// The async store underneath.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// Runs `f(store)` on the runtime and waits for it.
    pub fn run<T, Fut>(&self, f: impl FnOnce(Store) -> Fut) -> Result<T>
    where
        T: Send + 'static,
        Fut: std::future::Future<Output = Result<T>> + Send + 'static,
    {
        let runtime = self.runtime.as_ref().expect("runtime lives until drop");
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let fut = f(self.store.clone());
        runtime.spawn(async move {
            let _ = tx.send(fut.await);
        });
        rx.recv().map_err(|_| StoreError::Open {
            url: self.store.url().to_string(),
            message: "store task was cancelled".into(),
        })?
    }

    /// [`Store::write_checkpoint`]: every part, then the manifest.
    pub fn write_checkpoint(
        &self,
        meta: CheckpointMeta,
        parts: Vec<(String, Bytes)>,
    ) -> Result<Manifest> {
        self.run(move |s| async move { s.write_checkpoint(meta, parts).await })
    }

    /// [`Store::list_checkpoints`].
    pub fn list_checkpoints(&self, run: &str) -> Result<Vec<CheckpointInfo>> {
        let run = run.to_string();
        self.run(move |s| async move { s.list_checkpoints(&run).await })
    }

    /// [`Store::latest_valid`].
    pub fn latest_valid(&self, run: &str) -> Result<LatestValid> {
        let run = run.to_string();
        self.run(move |s| async move { s.latest_valid(&run).await })
    }

    /// [`Store::read_checkpoint`].
    pub fn read_checkpoint(&self, run: &str, step: u64) -> Result<Checkpoint> {
        let run = run.to_string();
        self.run(move |s| async move { s.read_checkpoint(&run, step).await })
    }

    /// [`Store::apply_retention`].
    pub fn apply_retention(
        &self,
        run: &str,
        policy: &RetentionPolicy,
        metrics: Option<BTreeMap<u64, f64>>,
    ) -> Result<RetentionReport> {
        let run = run.to_string();
        let policy = policy.clone();
        self.run(move |s| async move { s.apply_retention(&run, &policy, metrics.as_ref()).await })
    }

    /// [`Store::write_eval_result`].
    pub fn write_eval_result(&self, result: &EvalResult) -> Result<()> {
        let result = result.clone();
        self.run(move |s| async move { s.write_eval_result(&result).await })
    }

    /// [`Store::read_eval_result`].
    pub fn read_eval_result(&self, run: &str, step: u64) -> Result<Option<EvalResult>> {
        let run = run.to_string();
        self.run(move |s| async move { s.read_eval_result(&run, step).await })
    }

    /// [`Store::read_eval_index`].
    pub fn read_eval_index(&self, run: &str) -> Result<Option<EvalIndex>> {
        let run = run.to_string();
        self.run(move |s| async move { s.read_eval_index(&run).await })
    }

    /// [`Store::update_eval_index`].
    pub fn update_eval_index<F>(&self, run: &str, update: F) -> Result<EvalIndex>
    where
        F: FnMut(&mut EvalIndex) + Send + 'static,
    {
        let run = run.to_string();
        self.run(move |s| async move { s.update_eval_index(&run, update).await })
    }
}

impl Drop for BlockingStore {
    /// Dropping a tokio runtime inside an async context panics; shutting it down in the
    /// background does not.
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}
