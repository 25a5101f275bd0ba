//! The single-process training loop: epochs of batches, Adam, the schedule, checkpoints.
//!
//! [`Trainer`] owns the model and the optimiser on an autodiff device; [`train`] drives it
//! over a dataset and reports to a [`TrainObserver`] (the worker's progress bar and logs).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::module::{ModuleMapper, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::Device;
use scipad_data::dataset::{open_dataset, Dataset, DatasetKind, DatasetOptions, IntrinsicsChoice};
use scipad_data::snippet::{SnippetLoader, SnippetOptions};
use scipad_model::precision;
use serde::{Deserialize, Serialize};

use crate::batch::{HostBatch, Prefetcher};
use crate::config::{
    BatchNormMode, DatasetKindConfig, IntrinsicsConfig, OptimizerKind, TrainConfig,
};
use crate::error::{Result, TrainError};
use crate::model::{build_model, ScipadModel};
use crate::sampler::{epoch_batches, steps_per_epoch};
use crate::schedule::learning_rate;
use crate::step::{StepMetrics, TrainStep};

/// The model, the optimiser and the step counter of one replica.
pub struct Trainer {
    config: TrainConfig,
    device: Device,
    model: Option<ScipadModel>,
    optim: ModuleOptimizer,
    step_fn: TrainStep,
    /// Optimiser steps applied so far.
    pub step: u64,
}

impl Trainer {
    /// Builds the networks on `device.autodiff()` with weights seeded by `run.seed`.
    /// Returns the trainer and a line per pretrained file loaded.
    ///
    /// # Errors
    /// Configuration values the model refuses, unreadable pretrained weights.
    pub fn new(config: TrainConfig, device: &Device) -> Result<(Self, Vec<String>)> {
        let device = device.clone().autodiff();
        if let Some(dtype) = config.run.precision.conv_dtype() {
            if !device.supports_dtype(dtype) {
                return Err(TrainError::ConfigValue {
                    key: "run.precision".into(),
                    message: format!(
                        "the {:?} backend does not compute in {dtype:?}; use \"f32\"",
                        config.run.backend
                    ),
                });
            }
        }
        device.seed(config.run.seed);
        let (mut model, loaded) = build_model(&config.model, &device)?;
        if config.model.batch_norm == BatchNormMode::Running {
            model = model.map(&mut BatchNormToRunningStatistics::default());
        }
        let o = &config.optim;
        let decay = (o.weight_decay > 0.0).then(|| WeightDecayConfig::new(o.weight_decay as f32));
        let optim = match o.optimizer {
            OptimizerKind::Adam => AdamConfig::new()
                .with_beta_1(o.beta_1 as f32)
                .with_beta_2(o.beta_2 as f32)
                .with_epsilon(o.epsilon as f32)
                .with_weight_decay(decay)
                .init(),
            OptimizerKind::Sgd => SgdConfig::new().with_weight_decay(decay).init(),
        };
        let step_fn = TrainStep::from_config(&config);
        Ok((
            Trainer {
                config,
                device,
                model: Some(model),
                optim,
                step_fn,
                step: 0,
            },
            loaded,
        ))
    }

    /// The autodiff device the model lives on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The model being trained.
    pub fn model(&self) -> &ScipadModel {
        self.model
            .as_ref()
            .expect("the model is only taken during a step")
    }

    /// Replaces the model by `f(model)` (e.g. weights received from a peer).
    pub fn map_model(&mut self, f: impl FnOnce(ScipadModel) -> ScipadModel) {
        let model = self
            .model
            .take()
            .expect("the model is only taken during a step");
        self.model = Some(f(model));
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Gradients of one batch (no update): the part a data-parallel replica averages.
    ///
    /// # Errors
    /// See [`TrainStep::gradients`].
    pub fn gradients(&self, batch: &HostBatch) -> Result<(GradientsParams, StepMetrics)> {
        let batch = batch.to_device(&self.device);
        let _precision = precision::scope(self.config.run.precision);
        self.step_fn.gradients(self.model(), &batch, self.step + 1)
    }

    /// Applies `grads` with learning rate `lr` and counts the step.
    pub fn apply(&mut self, grads: GradientsParams, lr: f64) {
        let model = self
            .model
            .take()
            .expect("the model is only taken during a step");
        self.model = Some(self.optim.step(lr, model, grads));
        self.step += 1;
    }

    /// One whole step: gradients, then the update.
    ///
    /// # Errors
    /// See [`TrainStep::gradients`]; the weights are untouched on error.
    pub fn train_step(&mut self, batch: &HostBatch, lr: f64) -> Result<StepMetrics> {
        let (grads, metrics) = self.gradients(batch)?;
        self.apply(grads, lr);
        Ok(metrics)
    }

    /// Writes `<dir>/model.bpk` (burnpack weights), `optimizer.bin`, `config.toml` and
    /// `state.json`, through a temporary folder renamed into place, so a crash or a full
    /// disk never leaves a half-written checkpoint under the final name.
    ///
    /// # Errors
    /// [`TrainError::Checkpoint`] naming the file that could not be written.
    pub fn save_checkpoint(&self, dir: &Path, state: &CheckpointState) -> Result<()> {
        let fail = |path: &Path, e: &dyn std::fmt::Display| TrainError::Checkpoint {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let parent = dir.parent().unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(|e| fail(parent, &e))?;
        let tmp = parent.join(format!(
            ".{}.partial",
            dir.file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("checkpoint")
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| fail(&tmp, &e))?;
        let weights = self
            .model()
            .clone()
            .valid()
            .into_record()
            .into_bytes()
            .map_err(|e| fail(dir, &format!("{e:?}")))?;
        let optim = self
            .optim
            .into_bytes()
            .map_err(|e| fail(dir, &format!("{e:?}")))?;
        let state_json = serde_json::to_vec_pretty(state).expect("checkpoint state serialises");
        for (name, bytes) in [
            ("model.bpk", &weights[..]),
            ("optimizer.bin", &optim[..]),
            ("config.toml", self.config.to_toml().as_bytes()),
            ("state.json", &state_json[..]),
        ] {
            let path = tmp.join(name);
            std::fs::write(&path, bytes).map_err(|e| fail(&path, &e))?;
        }
        let _ = std::fs::remove_dir_all(dir);
        std::fs::rename(&tmp, dir).map_err(|e| fail(dir, &e))?;
        Ok(())
    }
}

/// Turns BatchNorm's `training` flags off, so it normalises with its running statistics
/// (evaluation mode) while gamma and beta keep training.
#[derive(Default)]
struct BatchNormToRunningStatistics {
    path: Vec<String>,
}

impl ModuleMapper for BatchNormToRunningStatistics {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_flag(&mut self, flag: Param<burn::module::Flag>) -> Param<burn::module::Flag> {
        // The model has no dropout, so every `training` flag is a BatchNorm's.
        match self.path.last().map(String::as_str) {
            Some("training") => flag.with_value(false),
            _ => flag,
        }
    }
}

/// Where training stood when a checkpoint was written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub step: u64,
    /// The epoch in progress (0-based).
    pub epoch: u32,
    /// Batches of that epoch already applied.
    pub batches_done: u64,
    pub learning_rate: f64,
    pub last: StepMetrics,
}

/// What the loop tells its observer.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    pub step: u64,
    /// Steps the run will take in all.
    pub total_steps: u64,
    pub epoch: u32,
    pub learning_rate: f64,
    pub metrics: StepMetrics,
    /// Wall time of this step, including waiting for data.
    pub step_seconds: f64,
    /// Time this step waited for its batch.
    pub data_wait_seconds: f64,
    /// Snippets per second over this step.
    pub images_per_second: f64,
}

/// The dataset and run shape, reported once at the start.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInfo {
    pub dataset: String,
    pub snippets: usize,
    pub steps_per_epoch: u64,
    pub total_steps: u64,
    pub run_dir: PathBuf,
    pub pretrained: Vec<String>,
}

/// Receives progress; every method has an empty default.
pub trait TrainObserver {
    fn on_start(&mut self, _info: &RunInfo) {}
    fn on_step(&mut self, _report: &StepReport) {}
    fn on_epoch_end(&mut self, _epoch: u32, _step: u64) {}
    fn on_checkpoint(&mut self, _path: &Path, _step: u64) {}
}

/// An observer that ignores everything.
pub struct Silent;
impl TrainObserver for Silent {}

/// The end of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    pub steps: u64,
    pub epochs_started: u32,
    pub first: StepMetrics,
    pub last: StepMetrics,
    pub last_checkpoint: Option<PathBuf>,
    pub seconds: f64,
}

/// Opens the dataset of `[data]` (the path may be overridden by `data.path`).
///
/// # Errors
/// The data layer's errors, naming the file.
pub fn open_training_data(config: &TrainConfig) -> Result<Arc<SnippetLoader>> {
    let d = &config.data;
    if d.path.is_empty() {
        return Err(TrainError::ConfigValue {
            key: "data.path".into(),
            message: "no dataset given (set data.path or pass --data DIR)".into(),
        });
    }
    let options = DatasetOptions {
        kind: match d.kind {
            DatasetKindConfig::Auto => None,
            DatasetKindConfig::Raw => Some(DatasetKind::KittiRaw),
            DatasetKindConfig::Odometry => Some(DatasetKind::KittiOdometry),
            DatasetKindConfig::Frames => Some(DatasetKind::OwnFrames),
        },
        split: (!d.split.is_empty()).then(|| PathBuf::from(&d.split)),
        intrinsics: match d.intrinsics {
            IntrinsicsConfig::Monodepth2 => IntrinsicsChoice::Monodepth2,
            IntrinsicsConfig::Calibration => IntrinsicsChoice::Calibration,
        },
        ..DatasetOptions::default()
    };
    let dataset: Arc<dyn Dataset> = Arc::from(open_dataset(&d.path, &options)?);
    let loader = SnippetLoader::new(
        dataset,
        SnippetOptions {
            height: d.height,
            width: d.width,
            augment: d.augment,
            seed: config.run.seed,
        },
    )?;
    Ok(Arc::new(loader))
}

/// The checkpoint folder of `step` in this run.
pub fn checkpoint_dir(config: &TrainConfig, step: u64) -> PathBuf {
    run_dir(config)
        .join("checkpoints")
        .join(format!("{step:010}"))
}

/// `<store>/runs/<run name>`.
pub fn run_dir(config: &TrainConfig) -> PathBuf {
    let store = config
        .run
        .store
        .strip_prefix("file://")
        .unwrap_or(&config.run.store);
    Path::new(store).join("runs").join(config.run_name())
}

/// Trains on `device` as `config` says and returns how it went.
///
/// # Errors
/// Data, model, objective and checkpoint errors, each naming what failed; a non-finite loss.
pub fn train(
    config: &TrainConfig,
    device: &Device,
    observer: &mut dyn TrainObserver,
) -> Result<RunSummary> {
    let started = Instant::now();
    let loader = open_training_data(config)?;
    let n = loader.len();
    let batch_size = config.optim.batch_size;
    let per_epoch = steps_per_epoch(n, 1, batch_size);
    if per_epoch == 0 {
        return Err(TrainError::ConfigValue {
            key: "optim.batch_size".into(),
            message: format!("{batch_size} is more than the {n} snippets of the dataset"),
        });
    }
    let planned = per_epoch * config.optim.epochs as u64;
    let total_steps = if config.run.max_steps > 0 {
        config.run.max_steps.min(planned)
    } else {
        planned
    };

    let (mut trainer, pretrained) = Trainer::new(config.clone(), device)?;
    observer.on_start(&RunInfo {
        dataset: loader.dataset().describe(),
        snippets: n,
        steps_per_epoch: per_epoch,
        total_steps,
        run_dir: run_dir(config),
        pretrained,
    });

    let mut first = None;
    let mut last = StepMetrics::default();
    let mut last_checkpoint = None;
    let mut epoch = 0u32;
    while trainer.step < total_steps {
        let lr = learning_rate(
            config.optim.learning_rate,
            &config.optim.lr_milestones,
            config.optim.lr_gamma,
            epoch,
        );
        let groups = epoch_batches(n, config.run.seed, epoch as u64, 0, 1, batch_size);
        let remaining = (total_steps - trainer.step) as usize;
        let groups: Vec<_> = groups.into_iter().take(remaining).collect();
        let mut prefetch = Prefetcher::start(
            loader.clone(),
            groups,
            config.data.loader_threads,
            config.data.prefetch_batches,
        )?;
        let mut batches_done = 0u64;
        loop {
            let t0 = Instant::now();
            let Some(batch) = prefetch.next_batch() else {
                break;
            };
            let batch = batch?;
            let waited = t0.elapsed().as_secs_f64();
            let metrics = trainer.train_step(&batch, lr)?;
            batches_done += 1;
            let secs = t0.elapsed().as_secs_f64();
            first.get_or_insert(metrics);
            last = metrics;
            observer.on_step(&StepReport {
                step: trainer.step,
                total_steps,
                epoch,
                learning_rate: lr,
                metrics,
                step_seconds: secs,
                data_wait_seconds: waited,
                images_per_second: batch.indices.len() as f64 / secs.max(1e-9),
            });
            let periodic =
                config.run.checkpoint_every > 0 && trainer.step % config.run.checkpoint_every == 0;
            if periodic && trainer.step < total_steps {
                let dir = checkpoint_dir(config, trainer.step);
                trainer.save_checkpoint(
                    &dir,
                    &CheckpointState {
                        step: trainer.step,
                        epoch,
                        batches_done,
                        learning_rate: lr,
                        last,
                    },
                )?;
                observer.on_checkpoint(&dir, trainer.step);
                last_checkpoint = Some(dir);
            }
        }
        drop(prefetch);
        let epoch_done = batches_done == per_epoch;
        observer.on_epoch_end(epoch, trainer.step);
        // Checkpoint at each epoch end and at the end of the run.
        if epoch_done || trainer.step >= total_steps {
            let (ck_epoch, ck_done) = if epoch_done {
                (epoch + 1, 0)
            } else {
                (epoch, batches_done)
            };
            let dir = checkpoint_dir(config, trainer.step);
            trainer.save_checkpoint(
                &dir,
                &CheckpointState {
                    step: trainer.step,
                    epoch: ck_epoch,
                    batches_done: ck_done,
                    learning_rate: lr,
                    last,
                },
            )?;
            observer.on_checkpoint(&dir, trainer.step);
            last_checkpoint = Some(dir);
        }
        epoch += 1;
    }
    Ok(RunSummary {
        steps: trainer.step,
        epochs_started: epoch,
        first: first.unwrap_or_default(),
        last,
        last_checkpoint,
        seconds: started.elapsed().as_secs_f64(),
    })
}
