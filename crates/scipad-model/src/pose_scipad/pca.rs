//! PCA, the positional clue aggregator (paper eq. 6-8).
//!
//! Three positional clues per level are embedded into a common `embed_dim`-channel space:
//! `F_p = C * (f(S_r) + f(S_a)) + g(P)`, where `S_r` is the CAFFE feature flow, `S_a` the
//! absolute feature position, `C` the CAFFE confidence and `P` the back-projected point cloud.
//! `f` (shared by flow and position, so that both use one (row, column) encoding) and `g` are
//! each `Conv1x1 -> ReLU -> BatchNorm -> Conv1x1`, in the released code's order.
//!
//! # Normalisation conventions
//! - Flow and point cloud are min-max normalised to [0, 1], `(x - min) / (max - min + 1e-8)`,
//!   over all channels and pixels of each sample. The released code takes min and max over
//!   the whole batch, which makes one sample's output depend on the others (and breaks
//!   data-parallel equivalence); [`PcaConfig::batch_min_max`] restores it.
//! - Absolute positions are `(2 * row / h - 1, 2 * col / w - 1)`, in [-1, 1) with channel 0 the
//!   row, as released. The paper says they are mapped to [0, 1]; we follow the code.
//! - BatchNorm of `f` sees the flow batch and, separately, the single position map, as the
//!   released code (in training mode each updates the running statistics).

use crate::precision::conv2d;
use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::activation::relu;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor, TensorData};

use super::error::ScipadPoseError;

/// Added to `max - min` in the min-max normalisation, as released.
pub const MIN_MAX_EPS: f64 = 1e-8;

/// One positional embedding `Conv1x1(in -> E) -> ReLU -> BatchNorm(E) -> Conv1x1(E -> E)`.
#[derive(Module, Debug)]
pub struct PositionEmbedding {
    /// First 1x1 convolution, `in_channels -> embed_dim`.
    pub conv1: Conv2d,
    /// BatchNorm after the ReLU.
    pub norm: BatchNorm,
    /// Second 1x1 convolution, `embed_dim -> embed_dim`.
    pub conv2: Conv2d,
}

impl PositionEmbedding {
    /// Builds an embedding of `in_channels` inputs into `embed_dim` channels.
    pub fn new(in_channels: usize, embed_dim: usize, device: &Device) -> Self {
        Self {
            conv1: Conv2dConfig::new([in_channels, embed_dim], [1, 1]).init(device),
            norm: BatchNormConfig::new(embed_dim).init(device),
            conv2: Conv2dConfig::new([embed_dim, embed_dim], [1, 1]).init(device),
        }
    }

    /// # Shapes
    /// `[B, in, h, w]` -> `[B, E, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(conv2d(&self.conv1, x)); // [B, E, h, w]
        conv2d(&self.conv2, self.norm.forward(x))
    }
}

/// Which clues PCA aggregates; every `false` is a Table V ablation.
#[derive(Config, Debug)]
pub struct PcaConfig {
    /// Embedding dimension `E`.
    #[config(default = 96)]
    pub embed_dim: usize,
    /// Use the feature flow term `f(S_r)` (ablation "w/o feature flow" when false).
    #[config(default = true)]
    pub use_flow: bool,
    /// Use the absolute position term `f(S_a)` (ablation "w/o absolute feature position").
    #[config(default = true)]
    pub use_position: bool,
    /// Use the point cloud term `g(P)` (ablation "w/o depth predictions").
    #[config(default = true)]
    pub use_points: bool,
    /// Multiply flow and position embeddings by the confidence (ablation "w/o confidence
    /// reweighting" when false).
    #[config(default = true)]
    pub use_confidence: bool,
    /// One embedding (3 input channels) for all three clues; the 2-channel flow and position
    /// are zero-padded to 3 (ablation "w/ shared embedding layer").
    #[config(default = false)]
    pub shared_embedding: bool,
    /// Min-max normalise over the whole batch as the released code does (default: per sample).
    #[config(default = false)]
    pub batch_min_max: bool,
}

impl PcaConfig {
    /// Builds the aggregator.
    ///
    /// # Errors
    /// A zero embedding dimension, or every clue switched off.
    pub fn init(&self, device: &Device) -> Result<Pca, ScipadPoseError> {
        if self.embed_dim == 0 {
            return Err(ScipadPoseError::BadConfig(
                "pca.embed_dim must be > 0".into(),
            ));
        }
        if !(self.use_flow || self.use_position || self.use_points) {
            return Err(ScipadPoseError::BadConfig(
                "pca: at least one of use_flow, use_position, use_points must be true".into(),
            ));
        }
        let (position, points) = if self.shared_embedding {
            (PositionEmbedding::new(3, self.embed_dim, device), None)
        } else {
            (
                PositionEmbedding::new(2, self.embed_dim, device),
                self.use_points
                    .then(|| PositionEmbedding::new(3, self.embed_dim, device)),
            )
        };
        Ok(Pca {
            position,
            points,
            config: self.clone(),
        })
    }
}

/// The positional clue aggregator. One `f` and one `g` serve all three levels, as in the
/// released code (the paper's eq. 8 writes per-level parameters `Theta_i`; the difference is
/// about 40 k parameters).
#[derive(Module, Debug)]
pub struct Pca {
    /// `f`: embedding of flow and absolute position (of all three clues when shared).
    pub position: PositionEmbedding,
    /// `g`: embedding of the point cloud; `None` when shared or when points are not used.
    pub points: Option<PositionEmbedding>,
    /// The switches this aggregator was built with (validated by [`PcaConfig::init`]).
    #[module(skip)]
    config: PcaConfig,
}

impl Pca {
    /// The configuration this aggregator was built with.
    pub fn config(&self) -> &PcaConfig {
        &self.config
    }

    /// `F_p = C * (f(norm(flow)) + f(position)) + g(norm(points))` (eq. 8), minus the terms
    /// switched off in the configuration.
    ///
    /// # Shapes
    /// - `flow`: `[B, 2, h, w]` (dy, dx); `confidence`: `[B, 1, h, w]`
    /// - `points`: `[B, 3, h, w]` camera coordinates (x, y, z) at this level
    /// - output: `[B, E, h, w]`
    pub fn forward(&self, flow: Tensor<4>, confidence: Tensor<4>, points: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = flow.dims();
        let device = flow.device();
        let per_sample = !self.config.batch_min_max;
        let embed2 = |x: Tensor<4>| {
            if self.config.shared_embedding {
                // [B, 2, h, w] -> [B, 3, h, w]: zero third channel
                self.position
                    .forward(x.pad([(0, 1), (0, 0), (0, 0)], PadMode::Constant(0.0)))
            } else {
                self.position.forward(x)
            }
        };

        let mut motion: Option<Tensor<4>> = None; // [B, E, h, w] (or [1, E, h, w])
        if self.config.use_flow {
            motion = Some(embed2(min_max_normalize(flow, per_sample)));
        }
        if self.config.use_position {
            let pos = embed2(absolute_positions(h, w, &device)); // [1, E, h, w]
            motion = Some(match motion {
                Some(m) => m + pos, // broadcast over the batch
                None => pos,
            });
        }
        let motion = motion.map(|m| {
            if self.config.use_confidence {
                m * confidence.clone()
            } else {
                m
            }
        });

        let cloud = self.config.use_points.then(|| {
            let points = min_max_normalize(points, per_sample);
            match &self.points {
                Some(g) => g.forward(points),
                None => self.position.forward(points),
            }
        });

        let [b, _, _, _] = confidence.dims();
        match (motion, cloud) {
            (Some(m), Some(c)) => m + c,
            // Position alone is one map for the whole batch: [1, E, h, w] -> [B, E, h, w].
            (Some(m), None) if m.dims()[0] != b => m.repeat_dim(0, b),
            (Some(m), None) => m,
            (None, Some(c)) => c,
            (None, None) => unreachable!("PcaConfig::init rejects a PCA with no clue"),
        }
    }
}

/// `(x - min) / (max - min + 1e-8)`, with min and max over all channels and pixels of each
/// sample (`per_sample`), or over the whole batch (the released code).
///
/// # Shapes
/// `[B, C, h, w]` -> `[B, C, h, w]`
pub fn min_max_normalize(x: Tensor<4>, per_sample: bool) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    if per_sample {
        let flat = x.clone().reshape([b, c * h * w]); // [B, C*h*w]
        let min = flat.clone().min_dim(1).reshape([b, 1, 1, 1]);
        let max = flat.max_dim(1).reshape([b, 1, 1, 1]);
        (x - min.clone()) / (max - min).add_scalar(MIN_MAX_EPS)
    } else {
        let min = x.clone().min().reshape([1, 1, 1, 1]);
        let max = x.clone().max().reshape([1, 1, 1, 1]);
        (x - min.clone()) / (max - min).add_scalar(MIN_MAX_EPS)
    }
}

/// Absolute feature positions `S_a` (eq. 6): channel 0 is `2 * row / h - 1`, channel 1 is
/// `2 * col / w - 1`, both in [-1, 1) (the released code; the paper says [0, 1]).
///
/// # Shapes
/// output `[1, 2, h, w]`
pub fn absolute_positions(h: usize, w: usize, device: &Device) -> Tensor<4> {
    let mut v = Vec::with_capacity(2 * h * w);
    v.extend((0..h * w).map(|i| 2.0 * (i / w) as f32 / h as f32 - 1.0));
    v.extend((0..h * w).map(|i| 2.0 * (i % w) as f32 / w as f32 - 1.0));
    Tensor::from_data(TensorData::new(v, [1, 2, h, w]), device)
}
