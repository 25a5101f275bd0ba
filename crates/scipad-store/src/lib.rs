//! Checkpoints in object storage.
//!
//! One store URL per run, opened with [`open_store`]: a local folder (a plain path or
//! `file:///path`, created if absent), `s3://bucket/prefix` (endpoint, region and
//! credentials from [`StoreOptions`] or the usual `AWS_*` variables), or `memory://name`
//! for tests. Keys inside it follow [`layout`]:
//!
//! ```text
//! runs/<run>/checkpoints/<step:010>/{model.bpk, optimizer.bin, config.toml, state.json, ...}
//! runs/<run>/checkpoints/<step:010>/manifest.json        the commit point
//! runs/<run>/checkpoints/<step:010>/eval/results.json    evaluated once
//! runs/<run>/eval_index.json
//! ```
//!
//! **A checkpoint without a valid manifest does not exist.** Parts (named byte blobs) are
//! uploaded first, as plain puts or, above [`StoreOptions::multipart_threshold`] (8 MiB by
//! default), as multipart uploads; then [`CheckpointWriter::commit`] creates `manifest.json`
//! with `PutMode::Create` (S3 `If-None-Match: *`), holding the format version, run, step,
//! epoch, world size, configuration digest, code version, creation time and every part's
//! size and SHA-256. A killed writer leaves no manifest, so nothing is visible; a second
//! commit of one step fails instead of replacing the first.
//!
//! Readers list manifests ([`Store::list_checkpoints`]), verify parts against them
//! ([`Store::verify_checkpoint`], [`Store::read_checkpoint`]), and resume from
//! [`Store::latest_valid`], which skips corrupt or incomplete checkpoints with a warning
//! naming them. [`plan_retention`] decides what to delete (last K, every M-th, best N by an
//! evaluation metric), and [`Store::apply_retention`] deletes manifests first, then parts,
//! never the newest checkpoint that verifies. [`eval`] holds the evaluator's results
//! convention. Everything is async (tokio); [`BlockingStore`] is a synchronous facade.
//!
//! ```no_run
//! # async fn demo() -> scipad_store::Result<()> {
//! use scipad_store::{open_store, CheckpointMeta, StoreOptions};
//! let store = open_store("s3://bucket/scipad", &StoreOptions::default())?;
//! let meta = CheckpointMeta {
//!     run: "kitti-r18".into(), step: 1000, epoch: 2, world_size: 4,
//!     config_digest: "sha256:…".into(), code_version: "0.1.0".into(),
//! };
//! let mut w = store.begin_checkpoint(meta).await?;
//! w.put_part("model.bpk", vec![0u8; 16]).await?;
//! w.put_part("state.json", b"{}".to_vec()).await?;
//! w.commit().await?;
//! let resume = store.latest_valid("kitti-r18").await?;
//! # Ok(()) }
//! ```

pub mod blocking;
pub mod checkpoint;
pub mod error;
pub mod eval;
pub mod fault;
pub mod layout;
pub mod manifest;
pub mod retention;
pub mod store;

pub use blocking::BlockingStore;
pub use checkpoint::{
    Checkpoint, CheckpointInfo, CheckpointWriter, LatestValid, PartWriter, SkippedCheckpoint,
};
pub use error::{Result, StoreError};
pub use eval::{manifest_digest, EvalIndex, EvalIndexEntry, EvalResult};
pub use manifest::{sha256_hex, CheckpointMeta, Manifest, PartInfo, MANIFEST_FORMAT};
pub use retention::{plan_retention, Goal, KeepBest, RetentionPolicy, RetentionReport};
pub use store::{
    memory_store, open_object_store, open_store, Store, StoreKind, StoreOptions, StoreUrl,
};
