//! The run configuration: one TOML file holds every hyperparameter.
//!
//! [`DEFAULT_CONFIG_TOML`] is the embedded default, with the source of each value in its
//! comments. A user file only needs the keys it changes; `--set section.key=value`
//! overrides (applied in order, after the file) win over the file. Unknown sections and keys
//! are errors that name the key and, for files, the line. The effective configuration is
//! logged at start and saved next to every checkpoint ([`TrainConfig::to_toml`]).

use std::path::Path;

use scipad_model::precision::Precision;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// The embedded default configuration (every key, documented).
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../default.toml");

/// Every setting of a training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub data: DataConfig,
    pub model: ModelConfig,
    pub loss: LossConfig,
    pub optim: OptimConfig,
    pub run: RunConfig,
    pub store: StoreConfig,
}

/// `[data]`: where the snippets come from and how they are prepared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Dataset location (folder, `file://`, `s3://`, `memory://`). Empty: must come from
    /// `--data`.
    pub path: String,
    /// `auto`, `raw`, `odometry` or `frames`.
    pub kind: DatasetKindConfig,
    /// Split file (e.g. Monodepth2's `splits/eigen_zhou/train_files.txt`). Empty: every
    /// frame whose neighbours exist.
    pub split: String,
    /// Training height and width (Monodepth2 / SCIPaD: 192 × 640).
    pub height: u32,
    pub width: u32,
    /// Random horizontal flip and colour jitter (Monodepth2's training augmentation).
    pub augment: bool,
    /// `monodepth2` (the fixed KITTI K every Monodepth2-family method trains with) or
    /// `calibration` (each drive's own P_rect).
    pub intrinsics: IntrinsicsConfig,
    /// Loader threads; 0 = the cores available.
    pub loader_threads: usize,
    /// Batches prepared ahead of the trainer.
    pub prefetch_batches: usize,
    /// Decode processes feeding the trainer through shared memory: `"auto"` (from the
    /// cores), or K; 0 = decode in-process on `loader_threads`.
    pub decoders: crate::batch_source::Decoders,
    /// Connect to `decoders` sidecars started under this pool name instead of starting
    /// them ("" = start our own).
    pub decoder_service: String,
    /// Load each target frame's semantic labels (`scipad_data::labels`: KITTI Raw layout,
    /// `<drive>/semantic/image_0X/<frame>.png`) for TriDepth's triplet loss.
    pub semantic_labels: bool,
}

/// `[model]`: the networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// `single` (Monodepth2's DepthNet alone) or `manydepth` (ManyDepth's multi-frame
    /// student trained with the DepthNet as its single-frame teacher; issue 14).
    pub depth: DepthNetKind,
    /// `scipad` (the paper's PoseNet) or `baseline` (Monodepth2's separate ResNet-18).
    pub pose_net: PoseNetKind,
    /// `full` (the paper) or `tiny` (every width / 4: tests and demos).
    pub size: SizeConfig,
    /// Table V ablation of the SCIPaD PoseNet, by name (`none` = the full model); see
    /// `scipad_model::pose_scipad::TableVAblation`.
    pub ablation: String,
    /// Train the feature-flow ResNet-50 instead of freezing it (Table V "unfrozen
    /// backbone"; worth trying when no ImageNet weights are supplied, since the frozen
    /// branch then holds random features).
    pub unfrozen_flow_backbone: bool,
    /// Depth range of the sigmoid disparity (Monodepth2: 0.1 to 100 m).
    pub min_depth: f64,
    pub max_depth: f64,
    /// torchvision ImageNet weights for ResNet-18 (`.pth` or `.safetensors`), loaded into
    /// the depth encoder and the pose encoder. Empty: random initialisation.
    pub resnet18_weights: String,
    /// torchvision ImageNet weights for ResNet-50, for SCIPaD's feature-flow branch.
    pub resnet50_weights: String,
    /// How BatchNorm normalises while training: `batch` (batch statistics, each replica its
    /// own, as PyTorch DDP) or `running` (the running statistics, as in evaluation mode).
    pub batch_norm: BatchNormMode,
}

/// `[loss]`: the objective (defaults are Monodepth2's; `preset` layers another family's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// `monodepth2`, `scipad_release`, `manydepth` or `tridepth`: which objective, and (when
    /// set in a file or `--set`) the configuration layer of that family put under the user's
    /// keys (see [`preset_layer`]).
    pub preset: LossPreset,
    /// Weight of TriDepth's triplet loss (applied when labels are given; 0 = off).
    pub triplet_weight: f64,
    /// Its margin.
    pub triplet_margin: f64,
    /// ManyDepth's motion masking of the multi-frame reprojection.
    pub motion_masking: bool,
    /// ManyDepth's static-frame and zero-pose augmentations, 25 % of the samples each.
    pub matching_augmentation: bool,
    pub ssim_weight: f64,
    pub l1_weight: f64,
    pub smoothness_weight: f64,
    pub num_scales: usize,
    pub automask: bool,
    pub automask_noise: f64,
    pub avg_reprojection: bool,
    pub warp_align_corners: bool,
}

/// `[optim]`: Adam and the learning-rate schedule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// `adam` (the paper) or `sgd` (plain SGD: the data-parallel equivalence check, where
    /// Adam's normalisation would hide a wrongly scaled gradient).
    pub optimizer: OptimizerKind,
    pub learning_rate: f64,
    pub epochs: u32,
    /// Epochs (0-based) at whose start the rate is multiplied by `lr_gamma`.
    pub lr_milestones: Vec<u32>,
    pub lr_gamma: f64,
    /// Snippets per step (per replica in data-parallel runs).
    pub batch_size: usize,
    pub beta_1: f64,
    pub beta_2: f64,
    pub epsilon: f64,
    pub weight_decay: f64,
    /// Multi-frame framework: at the start of this epoch (0-based) the teacher DepthNet and
    /// the PoseNet freeze (no more updates, BatchNorm on running statistics, the depth-bin
    /// range fixed) and the student goes on with a fresh optimiser and the schedule started
    /// again, as ManyDepth's `freeze_teacher` does (`--freeze_teacher_epoch`, 15). 0 = never
    /// (SCIPaD's release trains the teacher throughout).
    pub freeze_teacher_epoch: u32,
    /// A step whose (averaged) gradients hold NaN or infinity: `skip` it (no update, the
    /// optimiser state untouched, a warning; the step still counts, so the data order and
    /// the schedule do not shift), `stop` the run, or `apply` it as Monodepth2 does (one
    /// such step can turn every weight into NaN).
    pub non_finite_gradients: NonFiniteGradients,
    /// `skip`: this many skipped steps in a row end the run (a diverged run, not a rare
    /// overflow).
    pub max_consecutive_skips: u32,
}

/// `optim.non_finite_gradients`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NonFiniteGradients {
    Skip,
    Stop,
    Apply,
}

/// `[run]`: what runs, for how long, and where it writes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// `flex` (fast CPU, the default), `ndarray`, `wgpu` or `cuda`.
    pub backend: BackendKind,
    /// Stop after this many optimiser steps; 0 = run all `optim.epochs`.
    pub max_steps: u64,
    /// Seed of the weight initialisation, the data order and the augmentation.
    pub seed: u64,
    /// The checkpoint store (scipad-store): a local folder (a plain path or `file:///abs`),
    /// `s3://bucket/prefix` (see `[store]` and the `AWS_*` variables) or `memory://name`.
    pub store: String,
    /// `never` (start fresh; refuse a run that already has checkpoints), `auto` (resume from
    /// the newest valid checkpoint if there is one) or `always` (`--resume`: there must be one).
    pub resume: ResumeMode,
    /// Retention after each checkpoint: keep the newest this many (at least 1).
    pub keep_last: usize,
    /// Also keep every checkpoint whose step is a multiple of this (0 = off). Best-N by an
    /// evaluation metric is the evaluation service's to apply.
    pub keep_every: u64,
    /// Run name (the folder under `runs/`); empty = `run-<seed>`.
    pub name: String,
    /// Log a line every this many steps.
    pub log_every: u64,
    /// Also checkpoint every this many steps (0 = only at epoch ends and at the end).
    pub checkpoint_every: u64,
    /// Failed checkpoints in a row the run survives (logged, retried at the next one);
    /// 0 = the first failure ends the run. The last step's checkpoint must succeed.
    pub checkpoint_failures: u32,
    /// Data-parallel runs: replicas compare a checksum of their parameters every this
    /// many steps (0 = never).
    pub checksum_every: u64,
    /// The convolutions' compute type (`f32`, `bf16`, `f16`); weights, BatchNorm, the
    /// objective and Adam stay float32 (see `scipad_model::precision`).
    pub precision: Precision,
}

/// `[store]`: how to reach an S3 store. Every empty value falls back to the usual
/// environment variables (`AWS_ENDPOINT_URL`, `AWS_REGION`, `AWS_ALLOW_HTTP`, ...);
/// credentials come only from the environment (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
/// `AWS_SESSION_TOKEN`), never from this file, which is saved with every checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// S3 endpoint of an S3-compatible server (SeaweedFS, MinIO); "" = environment or AWS.
    pub endpoint: String,
    /// "" = `AWS_REGION` / `AWS_DEFAULT_REGION`.
    pub region: String,
    /// Allow `http://` endpoints (false = as `AWS_ALLOW_HTTP` says).
    pub allow_http: bool,
}

/// Whether a run resumes from its newest valid checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ResumeMode {
    Never,
    Auto,
    Always,
}

/// The optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    Adam,
    Sgd,
}

/// BatchNorm's behaviour during training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BatchNormMode {
    /// Normalise with the batch's statistics and update the running ones.
    Batch,
    /// Normalise with the running statistics and leave them alone (evaluation mode);
    /// gamma and beta still train.
    Running,
    /// Synchronised BatchNorm: the batch statistics of every replica's batch together
    /// (PyTorch's `SyncBatchNorm`), two small all-reduces per layer and step. One process
    /// alone trains as `batch`.
    Sync,
}

/// Which dataset reader (`auto` detects it from the folder).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKindConfig {
    Auto,
    Raw,
    Odometry,
    Frames,
}

/// Which intrinsics the loader uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntrinsicsConfig {
    Monodepth2,
    Calibration,
}

/// Which depth network is trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthNetKind {
    /// Monodepth2's single-frame DepthNet.
    Single,
    /// ManyDepth's multi-frame student with the DepthNet as its teacher.
    Manydepth,
}

/// Which objective the step minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LossPreset {
    /// Monodepth2's (`scipad_objective::loss`).
    Monodepth2,
    /// SCIPaD's released TriDepth-framework objective (`FrameworkLossConfig::scipad_release`).
    ScipadRelease,
    /// ManyDepth's (`FrameworkLossConfig::manydepth`).
    Manydepth,
    /// TriDepth's (`FrameworkLossConfig::tridepth`).
    Tridepth,
}

impl LossPreset {
    fn parse(text: &str) -> Option<Self> {
        match text {
            "monodepth2" => Some(LossPreset::Monodepth2),
            "scipad_release" => Some(LossPreset::ScipadRelease),
            "manydepth" => Some(LossPreset::Manydepth),
            "tridepth" => Some(LossPreset::Tridepth),
            _ => None,
        }
    }
}

/// The keys a preset sets under the user's own, with their sources.
///
/// - `scipad_release`: fengyi233/SCIPaD (commit 9d24467) `utils/config/defaults.py`
///   (max_depth 80 at line 48, sgt 0.1 at 30, sgt_isolated_margin 0.35 at 34,
///   scheduler_step_size 15 at 80, `freeze_teacher_and_pose = False`, no freeze epoch),
///   `configs/kitti_raw.yaml` (epochs 30, batch 8 at lines 7-8), and `trainer.py`, which has
///   no smoothness term.
/// - `manydepth`: nianticlabs/manydepth (commit a36212b) `manydepth/options.py`
///   (disparity_smoothness 1e-3, max_depth 100, batch_size 12, num_epochs 20,
///   scheduler_step_size 15, freeze_teacher_epoch 15); no triplet loss.
/// - `tridepth`: xingyuuchen/tri-depth (commit 4ae4085) `manydepth/options.py`: ManyDepth's
///   values plus sgt 0.1 and sgt_isolated_margin 0.65 (lines 27-31).
/// - `monodepth2`: nothing (the embedded defaults are Monodepth2's).
pub fn preset_layer(preset: LossPreset) -> &'static str {
    match preset {
        LossPreset::Monodepth2 => "",
        LossPreset::ScipadRelease => {
            "[model]\ndepth = \"manydepth\"\nmax_depth = 80.0\n\
             [loss]\nsmoothness_weight = 0.0\ntriplet_weight = 0.1\ntriplet_margin = 0.35\n\
             [optim]\nbatch_size = 8\nepochs = 30\nlr_milestones = [15]\n"
        }
        LossPreset::Manydepth => {
            "[model]\ndepth = \"manydepth\"\nmax_depth = 100.0\n\
             [loss]\nsmoothness_weight = 0.001\ntriplet_weight = 0.0\n\
             [optim]\nbatch_size = 12\nepochs = 20\nlr_milestones = [15]\nfreeze_teacher_epoch = 15\n"
        }
        LossPreset::Tridepth => {
            "[model]\ndepth = \"manydepth\"\nmax_depth = 100.0\n\
             [loss]\nsmoothness_weight = 0.001\ntriplet_weight = 0.1\ntriplet_margin = 0.65\n\
             [optim]\nbatch_size = 12\nepochs = 20\nlr_milestones = [15]\nfreeze_teacher_epoch = 15\n"
        }
    }
}

/// The preset a user file or the overrides ask for (the last one wins).
fn requested_preset(
    user: Option<&toml::Table>,
    overrides: &[String],
) -> Result<Option<LossPreset>> {
    let mut name = user
        .and_then(|t| t.get("loss"))
        .and_then(|l| l.get("preset"))
        .and_then(|p| p.as_str())
        .map(str::to_string);
    for o in overrides {
        if let Some((key, value)) = o.split_once('=') {
            if key.trim() == "loss.preset" {
                name = Some(value.trim().trim_matches('"').to_string());
            }
        }
    }
    match name {
        None => Ok(None),
        Some(n) => LossPreset::parse(&n)
            .map(Some)
            .ok_or_else(|| TrainError::ConfigValue {
                key: "loss.preset".into(),
                message: format!(
                "unknown preset `{n}` (expected monodepth2, scipad_release, manydepth or tridepth)"
            ),
            }),
    }
}

/// Which PoseNet is trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseNetKind {
    Scipad,
    Baseline,
}

/// Network size preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SizeConfig {
    Full,
    Tiny,
}

/// The burn backend the step runs on, chosen at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    Flex,
    Ndarray,
    Wgpu,
    Cuda,
    /// cubecl's CPU JIT runtime (fusion + autotune, like the GPU backends): for checking the
    /// GPU backends' kernel paths where there is no GPU. Slow; not a training backend.
    Cpu,
}

impl BackendKind {
    /// The name used in flags and the configuration.
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Flex => "flex",
            BackendKind::Ndarray => "ndarray",
            BackendKind::Wgpu => "wgpu",
            BackendKind::Cuda => "cuda",
            BackendKind::Cpu => "cpu",
        }
    }

    /// Parses `flex|ndarray|wgpu|cuda|cpu`.
    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "flex" => Ok(BackendKind::Flex),
            "ndarray" => Ok(BackendKind::Ndarray),
            "wgpu" => Ok(BackendKind::Wgpu),
            "cuda" => Ok(BackendKind::Cuda),
            "cpu" => Ok(BackendKind::Cpu),
            other => Err(TrainError::ConfigValue {
                key: "run.backend".into(),
                message: format!(
                    "unknown backend `{other}` (expected flex, ndarray, wgpu, cuda or cpu)"
                ),
            }),
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::from_toml_str(DEFAULT_CONFIG_TOML, "embedded default.toml")
            .expect("the embedded default configuration parses")
    }
}

impl TrainConfig {
    /// Parses a complete configuration (every key present), e.g. the embedded default or a
    /// saved effective configuration.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let config: TrainConfig = toml::from_str(text).map_err(|e| parse_error(origin, e))?;
        config.validate()?;
        Ok(config)
    }

    /// The default with a user file's keys on top (`path` may hold only some keys), then the
    /// `key=value` overrides in order.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let mut table: toml::Table =
            toml::from_str(DEFAULT_CONFIG_TOML).expect("the embedded default is a TOML table");
        let user = match path {
            Some(path) => {
                let text =
                    std::fs::read_to_string(path).map_err(|source| TrainError::ConfigIo {
                        path: path.to_path_buf(),
                        source,
                    })?;
                let origin = path.display().to_string();
                let user: toml::Table =
                    toml::from_str(&text).map_err(|e| parse_error(&origin, e))?;
                Some((user, origin, text))
            }
            None => None,
        };
        // A preset's layer goes between the defaults and the user's keys.
        if let Some(preset) = requested_preset(user.as_ref().map(|u| &u.0), overrides)? {
            let layer = preset_layer(preset);
            let layer_table: toml::Table =
                toml::from_str(layer).expect("the embedded presets are TOML tables");
            merge(&mut table, layer_table, "", "preset", layer)?;
        }
        if let Some((user, origin, text)) = user {
            merge(&mut table, user, "", &origin, &text)?;
        }
        for assignment in overrides {
            apply_override(&mut table, assignment)?;
        }
        let config: TrainConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| parse_error("configuration", e))?;
        config.validate()?;
        Ok(config)
    }

    /// The configuration as TOML (what is saved with every checkpoint).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a TrainConfig serialises to TOML")
    }

    /// The configuration as one line of JSON (for logs).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a TrainConfig serialises to JSON")
    }

    /// Checks values that TOML types cannot.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: String| {
            Err(TrainError::ConfigValue {
                key: key.into(),
                message,
            })
        };
        for (key, v) in [
            ("data.height", self.data.height),
            ("data.width", self.data.width),
        ] {
            if v < 64 || v % 32 != 0 {
                return bad(key, format!("{v} must be a multiple of 32 and at least 64 (the encoders downsample 32x)"));
            }
        }
        if self.optim.batch_size == 0 {
            return bad("optim.batch_size", "must be at least 1".into());
        }
        if !(self.optim.learning_rate > 0.0 && self.optim.learning_rate.is_finite()) {
            return bad(
                "optim.learning_rate",
                format!("{} must be positive", self.optim.learning_rate),
            );
        }
        if self.optim.non_finite_gradients == NonFiniteGradients::Skip
            && self.optim.max_consecutive_skips == 0
        {
            return bad(
                "optim.max_consecutive_skips",
                "must be at least 1 with non_finite_gradients = \"skip\" (use \"stop\" to end at the first)".into(),
            );
        }
        if self.optim.epochs == 0 {
            return bad("optim.epochs", "must be at least 1".into());
        }
        if !(self.model.min_depth > 0.0 && self.model.min_depth < self.model.max_depth) {
            return bad(
                "model.min_depth",
                format!(
                    "need 0 < min_depth < max_depth, got {} and {}",
                    self.model.min_depth, self.model.max_depth
                ),
            );
        }
        if self.loss.num_scales == 0 || self.loss.num_scales > 4 {
            return bad(
                "loss.num_scales",
                format!("{} must be 1 to 4", self.loss.num_scales),
            );
        }
        let framework = self.loss.preset != LossPreset::Monodepth2;
        if framework != (self.model.depth == DepthNetKind::Manydepth) {
            return bad(
                "model.depth",
                format!(
                    "`{}` does not go with loss.preset = {:?}: `single` needs monodepth2, \
                     `manydepth` one of scipad_release, manydepth or tridepth",
                    if framework { "single" } else { "manydepth" },
                    self.loss.preset
                ),
            );
        }
        if self.optim.freeze_teacher_epoch > 0 && !framework {
            return bad(
                "optim.freeze_teacher_epoch",
                format!(
                    "{} freezes the multi-frame framework's teacher; the single-frame \
                     DepthNet has none (set 0, or model.depth = manydepth)",
                    self.optim.freeze_teacher_epoch
                ),
            );
        }
        if self.data.semantic_labels && !(framework && self.loss.triplet_weight > 0.0) {
            return bad(
                "data.semantic_labels",
                format!(
                    "labels feed TriDepth's triplet loss, which needs a framework loss.preset \
                     (scipad_release or tridepth) and loss.triplet_weight > 0 (got preset {:?}, \
                     weight {})",
                    self.loss.preset, self.loss.triplet_weight
                ),
            );
        }
        for (key, v) in [
            ("loss.triplet_weight", self.loss.triplet_weight),
            ("loss.triplet_margin", self.loss.triplet_margin),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(key, format!("{v} must be finite and >= 0"));
            }
        }
        if self.run.keep_last == 0 {
            return bad(
                "run.keep_last",
                "must be at least 1 (the newest checkpoint is what a resume loads)".into(),
            );
        }
        if self.run.log_every == 0 {
            return bad("run.log_every", "must be at least 1".into());
        }
        if self.model.ablation != "none" {
            scipad_model::pose_scipad::TableVAblation::parse(&self.model.ablation).map_err(
                |e| TrainError::ConfigValue {
                    key: "model.ablation".into(),
                    message: e.to_string(),
                },
            )?;
        }
        Ok(())
    }

    /// The run's name: `run.name`, or `run-<seed>`.
    pub fn run_name(&self) -> String {
        if self.run.name.is_empty() {
            format!("run-{}", self.run.seed)
        } else {
            self.run.name.clone()
        }
    }
}

fn parse_error(origin: &str, e: toml::de::Error) -> TrainError {
    TrainError::ConfigParse {
        origin: origin.to_string(),
        message: e.to_string().trim_end().to_string(),
    }
}

/// Line number (1-based) of the first line of `text` that starts with `key`.
fn line_of(text: &str, key: &str) -> Option<usize> {
    text.lines()
        .position(|l| {
            let l = l.trim_start();
            l.starts_with(key) && l[key.len()..].trim_start().starts_with(['=', ' ', ']'])
                || l == format!("[{key}]")
        })
        .map(|i| i + 1)
}

/// Copies `user`'s keys into `base`, refusing keys `base` does not have.
fn merge(
    base: &mut toml::Table,
    user: toml::Table,
    prefix: &str,
    origin: &str,
    text: &str,
) -> Result<()> {
    for (key, value) in user {
        let full = if prefix.is_empty() {
            key.clone()
        } else {
            format!("{prefix}.{key}")
        };
        let Some(slot) = base.get_mut(&key) else {
            let at = line_of(text, &key)
                .map(|l| format!(" (line {l})"))
                .unwrap_or_default();
            return Err(TrainError::ConfigParse {
                origin: origin.to_string(),
                message: format!(
                    "unknown key `{full}`{at}; see `scipad-worker --print-config` for every key"
                ),
            });
        };
        match (slot, value) {
            (toml::Value::Table(slot), toml::Value::Table(value)) => {
                merge(slot, value, &full, origin, text)?
            }
            (toml::Value::Table(_), _) => {
                return Err(TrainError::ConfigParse {
                    origin: origin.to_string(),
                    message: format!("`{full}` is a section, not a value"),
                });
            }
            (slot, value) => *slot = value,
        }
    }
    Ok(())
}

/// Applies one `section.key=value` override; `value` is TOML (`8`, `true`, `"x"`, `[15]`),
/// and a bare word is taken as a string.
fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<()> {
    let origin = format!("--set {assignment}");
    let Some((key, raw)) = assignment.split_once('=') else {
        return Err(TrainError::ConfigParse {
            origin,
            message: "expected section.key=value".into(),
        });
    };
    let key = key.trim();
    let raw = raw.trim();
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("parsed one key"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or_default();
    let mut node = table;
    for part in parts {
        node = match node.get_mut(part) {
            Some(toml::Value::Table(t)) => t,
            _ => {
                return Err(TrainError::ConfigParse {
                    origin,
                    message: format!("unknown section `{part}` in `{key}`"),
                })
            }
        };
    }
    match node.get_mut(last) {
        Some(toml::Value::Table(_)) | None => Err(TrainError::ConfigParse {
            origin,
            message: format!(
                "unknown key `{key}`; see `scipad-worker --print-config` for every key"
            ),
        }),
        Some(slot) => {
            *slot = value;
            Ok(())
        }
    }
}
