//! The single-process training loop: epochs of batches, Adam, the schedule, checkpoints.
//!
//! [`Trainer`] owns the model and the optimiser on an autodiff device; [`train`] drives it
//! over a dataset and reports to a [`TrainObserver`] (the worker's progress bar and logs).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::module::{ModuleMapper, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, SgdConfig};
use burn::store::ModuleRecord;
use burn::tensor::Device;
use scipad_data::dataset::{open_dataset, Dataset, DatasetKind, DatasetOptions, IntrinsicsChoice};
use scipad_data::snippet::{SnippetLoader, SnippetOptions};
use scipad_model::precision;
use serde::{Deserialize, Serialize};

use crate::batch::IntoDeviceBatch;
use crate::batch_source::{BatchSource, SourcePlan, WaitStats};
use crate::checkpoint::{find_resume, CheckpointSink, MODEL_PART, OPTIMIZER_PART};
use crate::config::{
    BatchNormMode, DatasetKindConfig, IntrinsicsConfig, NonFiniteGradients, OptimizerKind,
    TrainConfig,
};
use crate::error::{Result, TrainError};
use crate::model::{build_model, ScipadModel};
use crate::sampler::{epoch_batches, steps_per_epoch};
use crate::schedule::{learning_rate_at, teacher_freeze_epoch};
use crate::step::{StepMetrics, TrainStep};

/// The model, the optimiser and the step counter of one replica.
/// What [`Trainer::snapshot`] keeps.
#[derive(Clone)]
pub struct TrainerSnapshot {
    model: ScipadModel,
    optim: ModuleOptimizer,
    /// The step counter at the snapshot.
    pub step: u64,
    /// The skipped-step counters (all, in a row) at the snapshot.
    skipped: (u64, u32),
    teacher_frozen: bool,
}

pub struct Trainer {
    config: TrainConfig,
    device: Device,
    model: Option<ScipadModel>,
    optim: ModuleOptimizer,
    step_fn: TrainStep,
    /// Steps taken so far (a skipped one counts too: see [`Trainer::apply`]).
    pub step: u64,
    /// Steps skipped for NaN or infinite gradients, in this process's run.
    pub skipped_steps: u64,
    /// Skipped steps since the last applied one.
    skipped_in_a_row: u32,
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
        let optim = new_optimizer(&config.optim);
        let step_fn = TrainStep::from_config(&config);
        Ok((
            Trainer {
                config,
                device,
                model: Some(model),
                optim,
                step_fn,
                step: 0,
                skipped_steps: 0,
                skipped_in_a_row: 0,
            },
            loaded,
        ))
    }

    /// Called before each step with the step's epoch: at `optim.freeze_teacher_epoch` the
    /// multi-frame framework's teacher DepthNet and PoseNet freeze (ManyDepth's
    /// `freeze_teacher`): their parameters stop taking gradients, their BatchNorms normalise
    /// with the running statistics, the depth-bin range stops following the teacher, and the
    /// student continues with a fresh optimiser. A run resumed past the freeze freezes again
    /// but keeps the optimiser state its checkpoint restored (the student's, after the freeze).
    pub fn prepare_epoch(&mut self, epoch: u32, steps_per_epoch: u64) {
        let Some(freeze) = teacher_freeze_epoch(&self.config) else {
            return;
        };
        if epoch < freeze || self.teacher_frozen() {
            return;
        }
        self.map_model(|m| ScipadModel {
            depth: m
                .depth
                .no_grad()
                .map(&mut BatchNormToRunningStatistics::default()),
            pose: m
                .pose
                .no_grad()
                .map(&mut BatchNormToRunningStatistics::default()),
            multi: m.multi,
        });
        self.set_teacher_frozen(true);
        // Steps applied before the freeze's first step: the optimiser holds the teacher's
        // moments, so it starts afresh (a checkpoint from after the freeze has none).
        let reset = self.step <= freeze as u64 * steps_per_epoch;
        if reset {
            self.optim = new_optimizer(&self.config.optim);
        }
        tracing::info!(
            epoch,
            step = self.step + 1,
            optimiser_reset = reset,
            "teacher DepthNet and PoseNet frozen; the multi-frame student trains on"
        );
    }

    /// Whether the multi-frame framework's teacher is frozen (see [`Self::prepare_epoch`]).
    /// The objective's `train_teacher` is the one place this is kept.
    pub fn teacher_frozen(&self) -> bool {
        self.step_fn
            .framework
            .as_ref()
            .is_some_and(|f| !f.train_teacher)
    }

    fn set_teacher_frozen(&mut self, frozen: bool) {
        if let Some(f) = self.step_fn.framework.as_mut() {
            // The teacher's loss leaves the objective and its depth stops moving the range.
            f.train_teacher = !frozen;
        }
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

    /// The model, the optimiser state and the step counter as they are now, to come back
    /// to with [`Trainer::rollback`]. Cheap: burn's tensors are shared, not copied (but
    /// BatchNorm running statistics are shared state: keep their values separately).
    pub fn snapshot(&self) -> TrainerSnapshot {
        TrainerSnapshot {
            model: self.model().clone(),
            optim: self.optim.clone(),
            step: self.step,
            skipped: (self.skipped_steps, self.skipped_in_a_row),
            teacher_frozen: self.teacher_frozen(),
        }
    }

    /// Back to `snapshot`: a step applied since is undone.
    pub fn rollback(&mut self, snapshot: &TrainerSnapshot) {
        self.model = Some(snapshot.model.clone());
        self.optim = snapshot.optim.clone();
        self.step = snapshot.step;
        (self.skipped_steps, self.skipped_in_a_row) = snapshot.skipped;
        self.set_teacher_frozen(snapshot.teacher_frozen);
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
    ///
    /// The device's random generator (the auto-mask's tie-breaking noise) is seeded from
    /// `(run.seed, step)` first, so a step's draws do not depend on the steps before it: a
    /// resumed run draws what an uninterrupted one would.
    ///
    /// `batch` is a [`HostBatch`](crate::batch::HostBatch) (moved onto the device without a host copy) or a
    /// `&HostBatch` (copied).
    pub fn gradients(&self, batch: impl IntoDeviceBatch) -> Result<(GradientsParams, StepMetrics)> {
        self.device
            .seed(step_seed(self.config.run.seed, self.step + 1));
        let batch = batch.into_device_batch(&self.device);
        let _precision = precision::scope(self.config.run.precision);
        self.step_fn.gradients(self.model(), &batch, self.step + 1)
    }

    /// Applies `grads` with learning rate `lr` and counts the step. Gradients holding NaN
    /// or infinity are handled as `optim.non_finite_gradients` says: `skip` leaves the
    /// weights and the optimiser state as they are (the step still counts, as PyTorch's
    /// `GradScaler` skips an overflowing step); `apply` does not look.
    ///
    /// # Errors
    /// [`TrainError::NonFiniteGradients`] with `stop`, or with `skip` after
    /// `optim.max_consecutive_skips` skipped steps in a row; the weights are untouched.
    pub fn apply(&mut self, grads: GradientsParams, lr: f64) -> Result<()> {
        let finite = self.config.optim.non_finite_gradients == NonFiniteGradients::Apply
            || gradients_are_finite(self.model(), &grads);
        self.apply_known(grads, lr, finite)
    }

    /// [`Self::apply`] for a caller that already knows whether `grads` are finite (a
    /// data-parallel replica scans the averaged gradient on the host, which saves the
    /// device reduction and its sync).
    ///
    /// # Errors
    /// As [`Self::apply`].
    pub fn apply_known(&mut self, grads: GradientsParams, lr: f64, finite: bool) -> Result<()> {
        let policy = self.config.optim.non_finite_gradients;
        if policy != NonFiniteGradients::Apply && !finite {
            let step = self.step + 1;
            self.skipped_in_a_row += 1;
            let limit = self.config.optim.max_consecutive_skips;
            if policy == NonFiniteGradients::Stop || self.skipped_in_a_row >= limit {
                return Err(TrainError::NonFiniteGradients {
                    step,
                    in_a_row: self.skipped_in_a_row,
                    skipped: self.skipped_steps,
                    applied: self.step,
                });
            }
            self.skipped_steps += 1;
            self.step = step;
            // Rare, so it can afford a read-back of every gradient: which parameters went
            // bad is the first clue to why.
            let bad = non_finite_gradient_paths(self.model(), &grads);
            tracing::warn!(
                step,
                in_a_row = self.skipped_in_a_row,
                skipped = self.skipped_steps,
                count = bad.len(),
                parameters = %bad.join(" "),
                "the gradients hold NaN or infinity: step skipped (optim.non_finite_gradients)"
            );
            return Ok(());
        }
        self.skipped_in_a_row = 0;
        let model = self
            .model
            .take()
            .expect("the model is only taken during a step");
        self.model = Some(self.optim.step(lr, model, grads));
        self.step += 1;
        Ok(())
    }

    /// One whole step: gradients, then the update.
    ///
    /// # Errors
    /// See [`TrainStep::gradients`] and [`Self::apply`]; the weights are untouched on error.
    pub fn train_step(&mut self, batch: impl IntoDeviceBatch, lr: f64) -> Result<StepMetrics> {
        let (grads, metrics) = self.gradients(batch)?;
        self.apply(grads, lr)?;
        Ok(metrics)
    }

    /// The weights (burnpack, with the parameter ids the optimiser state is keyed by) and the
    /// optimiser state, as [`crate::checkpoint::CheckpointSink::save`] stores them.
    ///
    /// # Errors
    /// Serialisation failed (the message says which).
    pub fn state_bytes(&self) -> std::result::Result<(bytes::Bytes, bytes::Bytes), String> {
        let weights = self
            .model()
            .clone()
            .valid()
            .into_record()
            .into_bytes()
            .map_err(|e| format!("cannot serialise the weights: {e:?}"))?;
        let optim = self
            .optim
            .into_bytes()
            .map_err(|e| format!("cannot serialise the optimiser state: {e:?}"))?;
        Ok((
            bytes::Bytes::from(weights.to_vec()),
            bytes::Bytes::from(optim.to_vec()),
        ))
    }

    /// Restores a checkpoint's weights and optimiser state (from [`Self::state_bytes`]) and
    /// sets the step counter to `step`.
    ///
    /// # Errors
    /// [`TrainError::Checkpoint`] naming `location` and the part that does not load.
    pub fn restore(
        &mut self,
        model: &[u8],
        optimizer: &[u8],
        step: u64,
        location: &str,
    ) -> Result<()> {
        let fail = |part: &str, e: String| TrainError::Checkpoint {
            path: PathBuf::from(format!("{location}/{part}")),
            message: e,
        };
        let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(model.to_vec()))
            .map_err(|e| fail(MODEL_PART, format!("{e:?}")))?;
        let mut load_error = None;
        self.map_model(|m| match m.clone().try_load_record(record) {
            Ok(m) => m,
            Err(e) => {
                load_error = Some(format!("does not fit this model: {e:?}"));
                m
            }
        });
        if let Some(e) = load_error {
            return Err(fail(MODEL_PART, e));
        }
        let optim = self
            .optim
            .clone()
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(optimizer.to_vec()))
            .map_err(|e| fail(OPTIMIZER_PART, format!("{e:?}")))?;
        self.optim = optim;
        self.step = step;
        Ok(())
    }
}

/// Whether every gradient of `model`'s trainable parameters in `grads` is finite: one sum
/// per parameter, added up on the device and read back once (NaN and infinity survive a
/// sum; a sum that overflows float32 counts as infinite too).
pub fn gradients_are_finite(model: &ScipadModel, grads: &GradientsParams) -> bool {
    struct Sums<'a> {
        grads: &'a GradientsParams,
        sums: Vec<burn::tensor::Tensor<1>>,
    }
    impl burn::module::ModuleVisitor for Sums<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<burn::tensor::Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                self.sums.push(g.sum());
            }
        }
    }
    let mut v = Sums {
        grads,
        sums: Vec::new(),
    };
    model.visit(&mut v);
    if v.sums.is_empty() {
        return true;
    }
    let total: f32 = burn::tensor::Tensor::cat(v.sums, 0).sum().into_scalar();
    total.is_finite()
}

/// The paths (e.g. `pose.caffe.conv.weight`) of `model`'s parameters whose gradient in
/// `grads` holds NaN or infinity, in module order. Reads every such gradient's sum back.
pub fn non_finite_gradient_paths(model: &ScipadModel, grads: &GradientsParams) -> Vec<String> {
    struct Paths<'a> {
        grads: &'a GradientsParams,
        path: Vec<String>,
        bad: Vec<String>,
    }
    impl burn::module::ModuleVisitor for Paths<'_> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<burn::tensor::Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let sum: f32 = g.sum().into_scalar();
                if !sum.is_finite() {
                    self.bad.push(self.path.join("."));
                }
            }
        }
    }
    let mut v = Paths {
        grads,
        path: Vec::new(),
        bad: Vec::new(),
    };
    model.visit(&mut v);
    v.bad
}

/// The optimiser `[optim]` describes, with no state.
fn new_optimizer(o: &crate::config::OptimConfig) -> ModuleOptimizer {
    let decay = (o.weight_decay > 0.0).then(|| WeightDecayConfig::new(o.weight_decay as f32));
    match o.optimizer {
        OptimizerKind::Adam => AdamConfig::new()
            .with_beta_1(o.beta_1 as f32)
            .with_beta_2(o.beta_2 as f32)
            .with_epsilon(o.epsilon as f32)
            .with_weight_decay(decay)
            .init(),
        OptimizerKind::Sgd => SgdConfig::new().with_weight_decay(decay).init(),
    }
}

/// The device seed of step `step` (counted from 1) of a run seeded by `seed`.
fn step_seed(seed: u64, step: u64) -> u64 {
    // SplitMix64 of the pair: neighbouring steps and seeds get unrelated streams.
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5CA1_AB1E;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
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

/// Where training stood when a checkpoint was written (`state.json`): the data cursor
/// (`epoch`, `batches_done`) from which the run continues, the step counter and the
/// schedule's position (the rate is a function of the epoch; `learning_rate` records it).
/// At an epoch's end the cursor is the next epoch with nothing done.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub step: u64,
    /// The epoch in progress (0-based).
    pub epoch: u32,
    /// Batches (steps, in data-parallel runs) of that epoch already applied.
    pub batches_done: u64,
    /// The rate of the last step applied.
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
    /// Time this step was blocked waiting for its batch (the loader or the decoders were
    /// behind); what a metrics endpoint reports as the trainer's data wait.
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
    /// URL of the run's folder in the store.
    pub run_location: String,
    pub pretrained: Vec<String>,
    /// The checkpoint step the run resumed from.
    pub resumed_from: Option<u64>,
    /// Where the batches come from (in-process loader threads or decode workers).
    pub data_source: String,
}

/// Receives progress; every method has an empty default.
pub trait TrainObserver {
    fn on_start(&mut self, _info: &RunInfo) {}
    fn on_step(&mut self, _report: &StepReport) {}
    fn on_epoch_end(&mut self, _epoch: u32, _step: u64) {}
    /// `location`: the checkpoint's URL in the store.
    fn on_checkpoint(&mut self, _location: &str, _step: u64) {}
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
    /// URL of the last checkpoint written.
    pub last_checkpoint: Option<String>,
    pub seconds: f64,
    /// Time the loop was blocked waiting for batches.
    pub data_wait: WaitStats,
    /// Steps skipped for NaN or infinite gradients (`optim.non_finite_gradients`).
    pub skipped_steps: u64,
}

/// The data layer's options for `[data]` and `run.seed`: what [`open_training_data`] opens
/// and, through [`crate::batch_source::decode_config`], what the decode workers open.
pub fn loader_options(config: &TrainConfig) -> (DatasetOptions, SnippetOptions) {
    let d = &config.data;
    let dataset = DatasetOptions {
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
    let snippet = SnippetOptions {
        height: d.height,
        width: d.width,
        augment: d.augment,
        seed: config.run.seed,
    };
    (dataset, snippet)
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
    let (options, snippet) = loader_options(config);
    let dataset: Arc<dyn Dataset> = Arc::from(open_dataset(&d.path, &options)?);
    let loader = SnippetLoader::new(dataset, snippet)?.with_labels(d.semantic_labels);
    Ok(Arc::new(loader))
}

/// Trains on `device` as `config` says and returns how it went. Checkpoints go to
/// `run.store` at each epoch's end, at the end and every `run.checkpoint_every` steps, with
/// retention after each; with `run.resume` set, the run continues from its newest valid
/// checkpoint: weights, optimiser state, step, schedule and data cursor, so it takes the
/// same batches (and augmentation draws) as a run that never stopped.
///
/// # Errors
/// Data, model, objective, store and checkpoint errors, each naming what failed; a non-finite
/// loss; a resume that `run.resume` refuses (see [`find_resume`]).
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

    let sink = CheckpointSink::open(config, 1)?;
    let resume = find_resume(sink.store(), config)?;
    let mut local = config.clone();
    if resume.is_some() {
        // The checkpoint holds every weight: the ImageNet files are not read again.
        local.model.resnet18_weights.clear();
        local.model.resnet50_weights.clear();
    }
    let (mut trainer, pretrained) = Trainer::new(local, device)?;
    let (mut epoch, mut skip) = (0u32, 0u64);
    if let Some(r) = &resume {
        if r.manifest.world_size != 1 {
            return Err(TrainError::Resume(format!(
                "{} was trained by {} data-parallel workers; resume it with scipad-coord \
                 --workers {} (the data order depends on the world size)",
                r.location, r.manifest.world_size, r.manifest.world_size
            )));
        }
        let s = &r.state;
        if s.batches_done > per_epoch || s.epoch as u64 * per_epoch + s.batches_done != s.step {
            return Err(TrainError::Resume(format!(
                "{}: its data cursor (epoch {}, {} batches done, step {}) does not fit {} \
                 steps per epoch: the dataset or optim.batch_size changed",
                r.location, s.epoch, s.batches_done, s.step, per_epoch
            )));
        }
        trainer.restore(&r.model, &r.optimizer, s.step, &r.location)?;
        (epoch, skip) = (s.epoch, s.batches_done);
    }
    // One source for the whole run, so decoders start once and work across epoch ends:
    // every remaining batch of every epoch, in order, tagged with its epoch.
    let groups = {
        let (seed, first_epoch, first_skip) = (config.run.seed, epoch, skip as usize);
        (first_epoch..)
            .flat_map(move |e| {
                let skip = if e == first_epoch { first_skip } else { 0 };
                epoch_batches(n, seed, e as u64, 0, 1, batch_size)
                    .into_iter()
                    .skip(skip)
                    .map(move |g| Ok::<_, TrainError>((e, g)))
            })
            .take((total_steps - trainer.step) as usize)
    };
    let plan = SourcePlan::from_config(config, loader.clone())?;
    let mut source = BatchSource::start(plan, groups, config.data.prefetch_batches)?;
    observer.on_start(&RunInfo {
        dataset: loader.dataset().describe(),
        snippets: n,
        steps_per_epoch: per_epoch,
        total_steps,
        run_location: sink.run_location(),
        pretrained,
        resumed_from: resume.as_ref().map(|r| r.state.step),
        data_source: source.description().to_string(),
    });
    let mut last = resume.as_ref().map(|r| r.state.last).unwrap_or_default();
    drop(resume);

    let mut first = None;
    let mut last_checkpoint = None;
    let mut failures = crate::checkpoint::CheckpointFailures::new(config.run.checkpoint_failures);
    let mut save = |trainer: &Trainer,
                    observer: &mut dyn TrainObserver,
                    state: CheckpointState|
     -> Result<()> {
        let last = state.step >= total_steps;
        if let Some(location) = sink.save_or_tolerate(trainer, &state, last, &mut failures)? {
            observer.on_checkpoint(&location, state.step);
            last_checkpoint = Some(location);
        }
        Ok(())
    };
    while trainer.step < total_steps {
        let lr = learning_rate_at(config, epoch);
        trainer.prepare_epoch(epoch, per_epoch);
        // A resumed epoch continues after the batches its checkpoint had applied.
        let in_epoch = (per_epoch - skip).min(total_steps - trainer.step);
        let mut batches_done = std::mem::take(&mut skip);
        for _ in 0..in_epoch {
            let t0 = Instant::now();
            let Some((item, waited)) = source.next_batch() else {
                return Err(TrainError::Runtime(format!(
                    "the batch source ended before step {}",
                    trainer.step + 1
                )));
            };
            let (batch_epoch, batch) = item?;
            if batch_epoch != epoch {
                return Err(TrainError::Runtime(format!(
                    "step {}: a batch of epoch {batch_epoch} arrived in epoch {epoch}",
                    trainer.step + 1
                )));
            }
            let waited = waited.as_secs_f64();
            let snippets = batch.indices.len();
            let metrics = trainer.train_step(batch, lr)?;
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
                images_per_second: snippets as f64 / secs.max(1e-9),
            });
            let periodic =
                config.run.checkpoint_every > 0 && trainer.step % config.run.checkpoint_every == 0;
            if periodic && trainer.step < total_steps && batches_done < per_epoch {
                save(
                    &trainer,
                    observer,
                    CheckpointState {
                        step: trainer.step,
                        epoch,
                        batches_done,
                        learning_rate: lr,
                        last,
                    },
                )?;
            }
        }
        let epoch_done = batches_done == per_epoch;
        observer.on_epoch_end(epoch, trainer.step);
        // Checkpoint at each epoch end and at the end of the run.
        if epoch_done || trainer.step >= total_steps {
            let (ck_epoch, ck_done) = if epoch_done {
                (epoch + 1, 0)
            } else {
                (epoch, batches_done)
            };
            save(
                &trainer,
                observer,
                CheckpointState {
                    step: trainer.step,
                    epoch: ck_epoch,
                    batches_done: ck_done,
                    learning_rate: lr,
                    last,
                },
            )?;
        }
        epoch += 1;
    }
    let data_wait = source.wait();
    drop(source);
    Ok(RunSummary {
        steps: trainer.step,
        epochs_started: epoch,
        first: first.unwrap_or_default(),
        last,
        last_checkpoint,
        seconds: started.elapsed().as_secs_f64(),
        data_wait,
        skipped_steps: trainer.skipped_steps,
    })
}
