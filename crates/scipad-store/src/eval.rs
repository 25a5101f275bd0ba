//! Evaluation results next to checkpoints, and a per-run results index.
//!
//! The evaluator (`scipad-eval watch`) writes, for a checkpoint at step S of run R:
//! 1. any report files with [`Store::put_eval_file`] (`.../<S>/eval/<file>`, overwritten
//!    freely: they are not the commit point);
//! 2. `.../<S>/eval/results.json` with [`Store::write_eval_result`], a conditional create:
//!    the marker that S *has been evaluated*. A watcher that restarts mid-way finds no
//!    results and evaluates again; two watchers racing both evaluate, and the second create
//!    fails with [`StoreError::AlreadyExists`] (treat as done). So a checkpoint is evaluated
//!    (recorded) once.
//! 3. the result into `runs/<R>/eval_index.json` with [`Store::update_eval_index`], a
//!    read-modify-write that is conditional where the store can do it (see there). The index
//!    is derived data: it can always be rebuilt from the `results.json` files.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;

use bytes::Bytes;
use object_store::path::Path as StorePath;
use object_store::{ObjectStore, PutMode, PutOptions};
use serde::{Deserialize, Serialize};

use crate::checkpoint::CheckpointInfo;
use crate::error::{Result, StoreError};
use crate::layout::{self, check_name, EVAL_RESULTS};
use crate::manifest::{now_rfc3339, sha256_hex, Manifest};
use crate::store::Store;

/// Version of `results.json` and `eval_index.json`.
pub const EVAL_FORMAT: u32 = 1;

/// How many times [`Store::update_eval_index`] retries after losing a race.
const INDEX_ATTEMPTS: usize = 16;

/// SHA-256 of a manifest's canonical JSON: identifies exactly which checkpoint contents an
/// evaluation saw.
pub fn manifest_digest(m: &Manifest) -> String {
    sha256_hex(&serde_json::to_vec(m).expect("manifest serialises"))
}

/// `runs/<run>/checkpoints/<step>/eval/results.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// [`EVAL_FORMAT`].
    pub format_version: u32,
    pub run: String,
    pub step: u64,
    /// [`manifest_digest`] of the checkpoint evaluated.
    pub manifest_digest: String,
    /// RFC 3339 UTC.
    pub created: String,
    /// Flat metric names (`<split>/<metric>`, e.g. `eigen/abs_rel`, `odom09/ate`) → value.
    /// Retention's `keep_best` reads these.
    pub metrics: BTreeMap<String, f64>,
    /// Anything else the evaluator wants to keep (per-split tables, report file names, ...).
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub details: serde_json::Value,
}

impl EvalResult {
    /// A result for a listed checkpoint, created now.
    pub fn new(checkpoint: &CheckpointInfo, metrics: BTreeMap<String, f64>) -> Self {
        EvalResult {
            format_version: EVAL_FORMAT,
            run: checkpoint.manifest.run.clone(),
            step: checkpoint.step,
            manifest_digest: manifest_digest(&checkpoint.manifest),
            created: now_rfc3339(),
            metrics,
            details: serde_json::Value::Null,
        }
    }
}

/// One checkpoint's line in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalIndexEntry {
    pub created: String,
    pub metrics: BTreeMap<String, f64>,
    /// Key of the full result, relative to the store root.
    pub results: String,
}

/// `runs/<run>/eval_index.json`: every evaluated checkpoint of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalIndex {
    /// [`EVAL_FORMAT`].
    pub format_version: u32,
    pub run: String,
    /// Step → entry (JSON object keys are the steps as strings).
    pub results: BTreeMap<u64, EvalIndexEntry>,
}

impl EvalIndex {
    pub fn new(run: &str) -> Self {
        EvalIndex {
            format_version: EVAL_FORMAT,
            run: run.to_string(),
            results: BTreeMap::new(),
        }
    }

    /// Adds (or replaces) the entry of `result.step`.
    pub fn insert(&mut self, result: &EvalResult) {
        self.results.insert(
            result.step,
            EvalIndexEntry {
                created: result.created.clone(),
                metrics: result.metrics.clone(),
                results: layout::eval_key(&result.run, result.step, EVAL_RESULTS),
            },
        );
    }

    /// Step → value of one metric, for the steps that have it (the input of
    /// [`plan_retention`](crate::plan_retention)).
    pub fn metric(&self, name: &str) -> BTreeMap<u64, f64> {
        self.results
            .iter()
            .filter_map(|(&s, e)| e.metrics.get(name).map(|&v| (s, v)))
            .collect()
    }
}

impl Store {
    /// Writes `results.json` of `result.step` with conditional create.
    /// [`StoreError::AlreadyExists`] if that checkpoint already has a result.
    pub async fn write_eval_result(&self, result: &EvalResult) -> Result<()> {
        check_name("run name", &result.run)?;
        let key = layout::eval_key(&result.run, result.step, EVAL_RESULTS);
        let json = serde_json::to_vec_pretty(result).expect("eval result serialises");
        self.put(&key, json.into(), PutMode::Create).await?;
        Ok(())
    }

    /// The evaluation result of a checkpoint, `None` if it has not been evaluated.
    pub async fn read_eval_result(&self, run: &str, step: u64) -> Result<Option<EvalResult>> {
        check_name("run name", run)?;
        let key = layout::eval_key(run, step, EVAL_RESULTS);
        let Some((bytes, _)) = self.get_opt(&key).await? else {
            return Ok(None);
        };
        let r: EvalResult = serde_json::from_slice(&bytes).map_err(|e| StoreError::Invalid {
            location: self.location(&key),
            message: format!("not a valid evaluation result: {e}"),
        })?;
        Ok(Some(r))
    }

    /// Writes a report file into the checkpoint's `eval/` folder (overwriting).
    pub async fn put_eval_file(
        &self,
        run: &str,
        step: u64,
        name: &str,
        bytes: impl Into<Bytes>,
    ) -> Result<()> {
        check_name("run name", run)?;
        check_name("evaluation file name", name)?;
        if name == EVAL_RESULTS {
            return Err(StoreError::Usage(format!(
                "`{EVAL_RESULTS}` is written by write_eval_result"
            )));
        }
        let key = layout::eval_key(run, step, name);
        self.put(&key, bytes.into(), PutMode::Overwrite).await?;
        Ok(())
    }

    /// The run's evaluation index, `None` if nothing was recorded yet.
    pub async fn read_eval_index(&self, run: &str) -> Result<Option<EvalIndex>> {
        check_name("run name", run)?;
        let key = layout::eval_index_key(run);
        Ok(match self.get_opt(&key).await? {
            None => None,
            Some((bytes, _)) => Some(self.parse_index(&key, &bytes)?),
        })
    }

    fn parse_index(&self, key: &str, bytes: &[u8]) -> Result<EvalIndex> {
        let index: EvalIndex = serde_json::from_slice(bytes).map_err(|e| StoreError::Invalid {
            location: self.location(key),
            message: format!("not a valid evaluation index: {e}"),
        })?;
        if index.format_version != EVAL_FORMAT {
            return Err(StoreError::Invalid {
                location: self.location(key),
                message: format!(
                    "index format {} is not supported (this build reads {EVAL_FORMAT})",
                    index.format_version
                ),
            });
        }
        Ok(index)
    }

    /// Read-modify-write of the run's index: reads it (or starts an empty one), applies
    /// `update`, writes it back, and returns what was written.
    ///
    /// The write is conditional: `PutMode::Create` when there was no index, and
    /// `PutMode::Update` on the ETag/version that was read otherwise (S3 `If-Match`, memory).
    /// Losing a race re-reads and calls `update` again (so it must be repeatable, e.g. an
    /// insert), up to 16 times. Stores without conditional update (local folders:
    /// object_store's `LocalFileSystem` does not implement `PutMode::Update`) fall back to a
    /// plain overwrite, i.e. last writer wins between concurrent updaters; with one watcher
    /// per run that is harmless, and the index can be rebuilt from the `results.json` files.
    pub async fn update_eval_index<F>(&self, run: &str, mut update: F) -> Result<EvalIndex>
    where
        F: FnMut(&mut EvalIndex) + Send,
    {
        check_name("run name", run)?;
        let key = layout::eval_index_key(run);
        let path = StorePath::from(key.as_str());
        for _ in 0..INDEX_ATTEMPTS {
            let current = self.get_opt(&key).await?;
            let (mut index, mode) = match current {
                None => (EvalIndex::new(run), PutMode::Create),
                Some((bytes, version)) => {
                    let index = self.parse_index(&key, &bytes)?;
                    let conditional = !self.no_conditional_update.load(Ordering::Relaxed)
                        && (version.e_tag.is_some() || version.version.is_some());
                    let mode = if conditional {
                        PutMode::Update(version)
                    } else {
                        PutMode::Overwrite
                    };
                    (index, mode)
                }
            };
            update(&mut index);
            let json = serde_json::to_vec_pretty(&index).expect("eval index serialises");
            let opts = PutOptions {
                mode: mode.clone(),
                ..Default::default()
            };
            match self.object_store().put_opts(&path, json.into(), opts).await {
                Ok(_) => return Ok(index),
                Err(object_store::Error::AlreadyExists { .. })
                | Err(object_store::Error::Precondition { .. }) => {
                    tracing::debug!("{}: changed meanwhile, retrying", self.location(&key));
                }
                Err(object_store::Error::NotImplemented { .. })
                    if matches!(mode, PutMode::Update(_)) =>
                {
                    tracing::debug!(
                        "{}: store has no conditional update, falling back to overwrite",
                        self.location(&key)
                    );
                    self.no_conditional_update.store(true, Ordering::Relaxed);
                }
                Err(e) => return Err(self.err(&key, e)),
            }
        }
        Err(StoreError::Invalid {
            location: self.location(&key),
            message: format!("still changing after {INDEX_ATTEMPTS} attempts"),
        })
    }
}
