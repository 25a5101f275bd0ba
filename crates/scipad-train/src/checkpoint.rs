//! Checkpoints in the run's store (scipad-store): writing with retention, resuming, reading.
//!
//! A checkpoint of run `R` at step `S` is `runs/R/checkpoints/<S:010>/` in the store named by
//! `run.store`, with the parts [`MODEL_PART`] (burnpack weights), [`OPTIMIZER_PART`] (burn's
//! optimiser record: Adam's moments, keyed by the parameter ids `model.bpk` restores),
//! [`CONFIG_PART`] (the effective configuration) and [`STATE_PART`] (the data cursor,
//! [`CheckpointState`]), committed by `manifest.json` (sizes, SHA-256, step, epoch, world size,
//! [`config_digest`], code version). A checkpoint without a valid manifest does not exist.
//!
//! Resume ([`find_resume`]) loads the newest checkpoint whose parts verify; newer corrupt ones
//! are logged with a warning naming them and deleted, since the resumed run trains those
//! steps again and must be able to commit them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bytes::Bytes;
use scipad_store::{
    BlockingStore, CheckpointMeta, Manifest, RetentionPolicy, SkippedCheckpoint, StoreOptions,
};
use sha2::{Digest, Sha256};

use crate::config::{ResumeMode, TrainConfig};
use crate::error::{Result, TrainError};
use crate::trainer::{CheckpointState, Trainer};

/// The weights (burnpack).
pub const MODEL_PART: &str = "model.bpk";
/// The optimiser state (burnpack optimiser record).
pub const OPTIMIZER_PART: &str = "optimizer.bin";
/// The effective configuration (TOML).
pub const CONFIG_PART: &str = "config.toml";
/// The data cursor and step ([`CheckpointState`] as JSON).
pub const STATE_PART: &str = "state.json";

/// The version of the code, recorded in every manifest.
pub const CODE_VERSION: &str = env!("CARGO_PKG_VERSION");

/// SHA-256 (hex) of the run-wide configuration: the TOML with the worker-local keys
/// (`data.path`, `run.backend`, `run.store`, `data.loader_threads`, `data.decoders`,
/// `data.decoder_service`, `[store]`) and
/// `run.resume` blanked, since each process may mount the data and the store, pick its backend
/// and size its loader differently. The coordinator compares workers' configurations by it,
/// and every manifest records it.
pub fn config_digest(config: &TrainConfig) -> String {
    let mut c = config.clone();
    c.data.path.clear();
    c.run.store.clear();
    c.data.loader_threads = 0;
    c.data.decoders = Default::default();
    c.data.decoder_service.clear();
    c.run.backend = crate::config::BackendKind::Flex;
    c.run.resume = ResumeMode::Never;
    c.store = Default::default();
    hex_sha256(c.to_toml().as_bytes())
}

/// What must not change between a checkpoint and the run that resumes it: [`config_digest`]'s
/// TOML without the keys that only say how long and how visibly a run goes on (`run.max_steps`,
/// `optim.epochs`, `run.log_every`, `run.checkpoint_every`, `run.checksum_every`, retention,
/// `data.prefetch_batches`) and the ImageNet files (the checkpoint holds every weight).
fn resume_table(config: &TrainConfig) -> toml::Table {
    let mut c = config.clone();
    c.data.path.clear();
    c.run.store.clear();
    c.data.loader_threads = 0;
    c.data.decoders = Default::default();
    c.data.decoder_service.clear();
    c.data.prefetch_batches = 0;
    c.run.backend = crate::config::BackendKind::Flex;
    c.run.resume = ResumeMode::Never;
    c.store = Default::default();
    c.run.max_steps = 0;
    c.optim.epochs = 1;
    c.run.log_every = 1;
    c.run.checkpoint_every = 0;
    c.run.checksum_every = 0;
    c.run.keep_last = 1;
    c.run.keep_every = 0;
    c.model.resnet18_weights.clear();
    c.model.resnet50_weights.clear();
    toml::Table::try_from(&c).expect("a TrainConfig is a TOML table")
}

/// `section.key` of every value that differs between two tables.
fn differing_keys(a: &toml::Table, b: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    for k in keys {
        let full = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (a.get(k), b.get(k)) {
            (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                differing_keys(x, y, &full, out)
            }
            (x, y) if x != y => out.push(full),
            _ => {}
        }
    }
}

fn hex_sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The store options of `[store]` (empty values leave the `AWS_*` variables in charge).
pub fn store_options(config: &TrainConfig) -> StoreOptions {
    let s = &config.store;
    StoreOptions {
        endpoint: (!s.endpoint.is_empty()).then(|| s.endpoint.clone()),
        region: (!s.region.is_empty()).then(|| s.region.clone()),
        allow_http: s.allow_http.then_some(true),
        ..StoreOptions::default()
    }
}

fn store_error(e: scipad_store::StoreError) -> TrainError {
    TrainError::Store(e.to_string())
}

/// Opens the store of `run.store` with the options of `[store]`.
///
/// # Errors
/// [`TrainError::Store`]: an unusable URL, a folder that cannot be created.
pub fn open_run_store(config: &TrainConfig) -> Result<BlockingStore> {
    BlockingStore::open(&config.run.store, &store_options(config)).map_err(store_error)
}

/// Where a run's checkpoints go, and how many are kept.
pub struct CheckpointSink {
    store: BlockingStore,
    run: String,
    world_size: u32,
    digest: String,
    config_toml: String,
    retention: RetentionPolicy,
}

/// How many failed checkpoints in a row a run survives (`run.checkpoint_failures`); the
/// last step's checkpoint must always succeed, since nothing would retry it.
#[derive(Debug, Clone, Copy)]
pub struct CheckpointFailures {
    allowed: u32,
    in_a_row: u32,
}

impl CheckpointFailures {
    pub fn new(allowed: u32) -> Self {
        CheckpointFailures {
            allowed,
            in_a_row: 0,
        }
    }
}

impl CheckpointSink {
    /// Opens `config`'s store for checkpoints of `config.run_name()` trained by `world_size`
    /// replicas. The configuration saved with each checkpoint is `config` (not the trainer's
    /// copy, whose ImageNet paths may have been cleared).
    ///
    /// # Errors
    /// See [`open_run_store`]; a run name the store refuses.
    pub fn open(config: &TrainConfig, world_size: u32) -> Result<Self> {
        let store = open_run_store(config)?;
        let run = config.run_name();
        Ok(CheckpointSink {
            store,
            run,
            world_size,
            digest: config_digest(config),
            config_toml: config.to_toml(),
            retention: RetentionPolicy {
                keep_last: config.run.keep_last.max(1),
                keep_every: (config.run.keep_every > 0).then_some(config.run.keep_every),
                keep_best: None,
                keep_unevaluated: true,
            },
        })
    }

    pub fn store(&self) -> &BlockingStore {
        &self.store
    }

    pub fn run(&self) -> &str {
        &self.run
    }

    /// URL of the run's folder in the store (for messages).
    pub fn run_location(&self) -> String {
        self.store.store().location(&format!("runs/{}", self.run))
    }

    /// Writes `trainer`'s checkpoint at `state.step` (parts, then the manifest), then applies
    /// retention (a failure there is logged, not fatal). Returns the checkpoint's URL.
    ///
    /// # Errors
    /// [`TrainError::Checkpoint`] naming the checkpoint: serialisation, upload or commit failed
    /// (including a step that is already committed).
    pub fn save(&self, trainer: &Trainer, state: &CheckpointState) -> Result<String> {
        let location = self
            .store
            .store()
            .location(&scipad_store::layout::checkpoint_dir(&self.run, state.step));
        let fail = |message: String| TrainError::Checkpoint {
            path: PathBuf::from(&location),
            message,
        };
        let (model, optimizer) = trainer.state_bytes().map_err(fail)?;
        let state_json = serde_json::to_vec_pretty(state).expect("checkpoint state serialises");
        let parts: Vec<(String, Bytes)> = vec![
            (MODEL_PART.into(), model),
            (OPTIMIZER_PART.into(), optimizer),
            (CONFIG_PART.into(), Bytes::from(self.config_toml.clone())),
            (STATE_PART.into(), Bytes::from(state_json)),
        ];
        let meta = CheckpointMeta {
            run: self.run.clone(),
            step: state.step,
            epoch: state.epoch as u64,
            world_size: self.world_size,
            config_digest: self.digest.clone(),
            code_version: CODE_VERSION.to_string(),
        };
        self.store
            .write_checkpoint(meta, parts)
            .map_err(|e| fail(e.to_string()))?;
        match self.store.apply_retention(&self.run, &self.retention, None) {
            Ok(r) if !r.deleted.is_empty() => {
                tracing::info!(deleted = ?r.deleted, kept = ?r.kept, "retention");
            }
            Ok(_) => {}
            Err(e) => tracing::warn!("retention after {location} failed (kept everything): {e}"),
        }
        Ok(location)
    }

    /// [`CheckpointSink::save`] under a run's failure policy: a failed checkpoint (a full
    /// disk, an unreachable store) is logged and the run goes on, the next checkpoint
    /// retrying; `failures` decides when it is one too many. `Ok(None)`: failed, tolerated.
    ///
    /// # Errors
    /// The save failed and `failures` says the run must stop (its error names the checkpoint).
    pub fn save_or_tolerate(
        &self,
        trainer: &Trainer,
        state: &CheckpointState,
        last: bool,
        failures: &mut CheckpointFailures,
    ) -> Result<Option<String>> {
        match self.save(trainer, state) {
            Ok(location) => {
                failures.in_a_row = 0;
                Ok(Some(location))
            }
            Err(e) => {
                failures.in_a_row += 1;
                if last || failures.in_a_row > failures.allowed {
                    return Err(e);
                }
                tracing::error!(
                    error = %e,
                    in_a_row = failures.in_a_row,
                    allowed = failures.allowed,
                    "checkpoint failed; training goes on and the next checkpoint retries \
                     (run.checkpoint_failures)"
                );
                Ok(None)
            }
        }
    }

    /// Writes `name` (e.g. `coordinator.json`) into the run's folder, replacing it.
    ///
    /// # Errors
    /// [`TrainError::Store`] naming the object.
    pub fn put_run_file(&self, name: &str, bytes: Vec<u8>) -> Result<String> {
        let key = format!("runs/{}/{name}", self.run);
        let location = self.store.store().location(&key);
        let loc = location.clone();
        self.store
            .run(move |s| async move {
                use object_store::ObjectStore;
                s.object_store()
                    .put_opts(
                        &object_store::path::Path::from(key.as_str()),
                        Bytes::from(bytes).into(),
                        Default::default(),
                    )
                    .await
                    .map(|_| ())
                    .map_err(|e| scipad_store::StoreError::Request {
                        location: loc,
                        source: e,
                    })
            })
            .map_err(store_error)?;
        Ok(location)
    }
}

impl CheckpointSink {
    /// URL of `name` in the run's folder (for messages).
    pub fn run_file_location(&self, name: &str) -> String {
        self.store
            .store()
            .location(&format!("runs/{}/{name}", self.run))
    }

    /// The bytes of `name` in the run's folder, `None` if it does not exist.
    ///
    /// # Errors
    /// [`TrainError::Store`] naming the object: the store could not be read.
    pub fn get_run_file(&self, name: &str) -> Result<Option<Bytes>> {
        let key = format!("runs/{}/{name}", self.run);
        let location = self.store.store().location(&key);
        self.store
            .run(move |s| async move {
                use object_store::ObjectStoreExt;
                let path = object_store::path::Path::from(key.as_str());
                let got = match s.object_store().get(&path).await {
                    Ok(g) => g.bytes().await,
                    Err(object_store::Error::NotFound { .. }) => return Ok(None),
                    Err(e) => Err(e),
                };
                got.map(Some)
                    .map_err(|e| scipad_store::StoreError::Request {
                        location,
                        source: e,
                    })
            })
            .map_err(store_error)
    }
}

/// A checkpoint to resume from, verified.
#[derive(Debug, Clone)]
pub struct Resume {
    /// URL of the checkpoint folder.
    pub location: String,
    pub manifest: Manifest,
    pub state: CheckpointState,
    pub model: Bytes,
    pub optimizer: Bytes,
    /// Newer checkpoints that did not verify (each logged with a warning, then deleted).
    pub skipped: Vec<SkippedCheckpoint>,
}

/// The checkpoint `config`'s run resumes from, as `run.resume` says: `never` refuses a run
/// that already has checkpoints, `auto` takes the newest valid one if any, `always` requires
/// one. The checkpoint's configuration must match `config` but for the keys that only say how
/// long a run goes on (`run.max_steps`, `optim.epochs`, logging, cadence, retention) and the
/// process-local ones.
///
/// # Errors
/// [`TrainError::Resume`] with the reason; store errors (a transient error never falls back to
/// an older checkpoint).
pub fn find_resume(store: &BlockingStore, config: &TrainConfig) -> Result<Option<Resume>> {
    let run = config.run_name();
    let url = store.store().url().to_string();
    let mode = config.run.resume;
    if mode == ResumeMode::Never {
        let listed = store.list_checkpoints(&run).map_err(store_error)?;
        if let Some(last) = listed.last() {
            return Err(TrainError::Resume(format!(
                "run `{run}` in {url} already has {} checkpoint(s) (newest: step {}); resume it \
                 with --resume (run.resume = \"always\" or \"auto\"), or choose another run.name",
                listed.len(),
                last.step
            )));
        }
        return Ok(None);
    }
    let latest = store.latest_valid(&run).map_err(store_error)?;
    let Some(ck) = latest.checkpoint else {
        if mode == ResumeMode::Always {
            let why = if latest.skipped.is_empty() {
                "it has no checkpoints".to_string()
            } else {
                let names: Vec<String> = latest
                    .skipped
                    .iter()
                    .map(|s| format!("{}: {}", s.location, s.reason))
                    .collect();
                format!("none of its checkpoints verifies ({})", names.join("; "))
            };
            return Err(TrainError::Resume(format!(
                "cannot resume run `{run}` from {url}: {why}"
            )));
        }
        if !latest.skipped.is_empty() {
            return Err(TrainError::Resume(format!(
                "run `{run}` in {url} has checkpoints, but none verifies; refusing to start over \
                 on top of them (delete them or choose another run.name)"
            )));
        }
        return Ok(None);
    };
    let location = ck.info.location.clone();
    let fail = |message: String| TrainError::Resume(format!("{location}: {message}"));
    let part = |name: &str| ck.part(name).cloned().map_err(|e| fail(e.to_string()));
    let saved_text = String::from_utf8(part(CONFIG_PART)?.to_vec())
        .map_err(|_| fail(format!("{CONFIG_PART} is not UTF-8")))?;
    let saved = TrainConfig::from_toml_str(&saved_text, &format!("{location}/{CONFIG_PART}"))?;
    let mut differ = Vec::new();
    differing_keys(
        &resume_table(&saved),
        &resume_table(config),
        "",
        &mut differ,
    );
    if !differ.is_empty() {
        return Err(fail(format!(
            "it was trained with a different configuration ({} differ{}); resume with the \
             checkpoint's configuration or start a new run.name",
            differ.join(", "),
            if differ.len() == 1 { "s" } else { "" }
        )));
    }
    let state: CheckpointState = serde_json::from_slice(&part(STATE_PART)?)
        .map_err(|e| fail(format!("{STATE_PART}: {e}")))?;
    if state.step != ck.info.manifest.step {
        return Err(fail(format!(
            "{STATE_PART} says step {}, the manifest step {}",
            state.step, ck.info.manifest.step
        )));
    }
    for s in &latest.skipped {
        tracing::warn!(
            "resume skips checkpoint {} ({}); deleting it: this run trains those steps again",
            s.location,
            s.reason
        );
        let (run, step) = (run.clone(), s.step);
        store
            .run(move |st| async move { st.delete_checkpoint(&run, step).await })
            .map_err(store_error)?;
    }
    tracing::info!(
        checkpoint = %location,
        step = state.step,
        epoch = state.epoch,
        batches_done = state.batches_done,
        "resuming"
    );
    Ok(Some(Resume {
        model: part(MODEL_PART)?,
        optimizer: part(OPTIMIZER_PART)?,
        manifest: ck.info.manifest.clone(),
        location,
        state,
        skipped: latest.skipped,
    }))
}

/// Which checkpoint of a store to read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StepChoice {
    /// The newest one that verifies.
    Latest,
    Step(u64),
}

impl std::str::FromStr for StepChoice {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s == "latest" {
            return Ok(StepChoice::Latest);
        }
        s.parse()
            .map(StepChoice::Step)
            .map_err(|_| format!("`{s}` is neither a step number nor `latest`"))
    }
}

/// Reads (and verifies) one checkpoint of `run` from the store at `url`: its URL, manifest
/// and parts.
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the checkpoint (absent, corrupt part) or the store.
pub fn read_store_checkpoint(
    url: &str,
    options: &StoreOptions,
    run: &str,
    step: &StepChoice,
) -> Result<(String, Manifest, BTreeMap<String, Bytes>)> {
    let store = BlockingStore::open(url, options).map_err(store_error)?;
    let ck = match step {
        StepChoice::Step(s) => {
            store
                .read_checkpoint(run, *s)
                .map_err(|e| TrainError::Checkpoint {
                    path: PathBuf::from(url),
                    message: e.to_string(),
                })?
        }
        StepChoice::Latest => store
            .latest_valid(run)
            .map_err(store_error)?
            .checkpoint
            .ok_or_else(|| TrainError::Checkpoint {
                path: PathBuf::from(url),
                message: format!("run `{run}` has no checkpoint that verifies"),
            })?,
    };
    Ok((ck.info.location.clone(), ck.info.manifest.clone(), ck.parts))
}

/// A checkpoint of the store at `url` as a folder on local disk, for readers that take a
/// folder (`scipad-eval checkpoint`): a local store's checkpoint folder itself (verified),
/// or, for S3 and memory stores, its verified parts and manifest downloaded into
/// `scratch/<run>/<step:010>/`. Returns the folder and the step.
///
/// # Errors
/// See [`read_store_checkpoint`]; a scratch folder that cannot be written.
pub fn checkpoint_folder(
    url: &str,
    options: &StoreOptions,
    run: &str,
    step: &StepChoice,
    scratch: &Path,
) -> Result<(PathBuf, u64)> {
    let (location, manifest, parts) = read_store_checkpoint(url, options, run, step)?;
    let parsed = scipad_store::StoreUrl::parse(url).map_err(store_error)?;
    let key = scipad_store::layout::checkpoint_dir(run, manifest.step);
    if let scipad_store::StoreKind::Local(root) = parsed.kind() {
        return Ok((root.join(key), manifest.step));
    }
    let dir = scratch.join(run).join(format!("{:010}", manifest.step));
    let fail = |path: &Path, e: std::io::Error| TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: format!("cannot write the copy of {location}: {e}"),
    };
    std::fs::create_dir_all(&dir).map_err(|e| fail(&dir, e))?;
    for (name, bytes) in &parts {
        let path = dir.join(name);
        std::fs::write(&path, bytes).map_err(|e| fail(&path, e))?;
    }
    let path = dir.join(scipad_store::layout::MANIFEST);
    let json = serde_json::to_vec_pretty(&manifest).expect("a manifest serialises");
    std::fs::write(&path, json).map_err(|e| fail(&path, e))?;
    Ok((dir, manifest.step))
}

/// Checks a checkpoint folder on local disk against its `manifest.json`, if it has one
/// (folders of a local store always do; hand-made ones may not): every listed part's size and
/// SHA-256. Returns whether a manifest was found.
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the part that is missing or does not match.
pub fn verify_folder(dir: &Path) -> Result<bool> {
    let manifest_path = dir.join(scipad_store::layout::MANIFEST);
    let text = match std::fs::read(&manifest_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => {
            return Err(TrainError::Checkpoint {
                path: manifest_path,
                message: e.to_string(),
            })
        }
    };
    let manifest: Manifest = serde_json::from_slice(&text).map_err(|e| TrainError::Checkpoint {
        path: manifest_path.clone(),
        message: format!("not a valid manifest: {e}"),
    })?;
    for (name, want) in &manifest.parts {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|e| TrainError::Checkpoint {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let sha = scipad_store::sha256_hex(&bytes);
        if bytes.len() as u64 != want.size || sha != want.sha256 {
            return Err(TrainError::Checkpoint {
                path,
                message: format!(
                    "corrupt: {} bytes with SHA-256 {sha}, the manifest says {} bytes with {}",
                    bytes.len(),
                    want.size,
                    want.sha256
                ),
            });
        }
    }
    Ok(true)
}
