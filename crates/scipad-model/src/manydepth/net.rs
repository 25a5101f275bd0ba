//! ManyDepth's multi-frame depth network (the "student"): a ResNet encoder whose H/4
//! features are matched against a previous frame in a cost volume, the volume fed back into
//! the encoder, and Monodepth2's depth decoder.
//!
//! Layout of nianticlabs/manydepth `ResnetEncoderMatching` (`manydepth/networks/
//! resnet_encoder.py`, commit a36212b), kept identical in fengyi233/SCIPaD's `StuEnc`
//! (`networks/resnet_encoder.py:68-269`):
//! - `layer0 = conv1, bn1, relu` and `layer1 = maxpool, layer1` of a torchvision ResNet
//!   (lines 104-105) give the H/4 features of the current frame (with gradients) and, under
//!   `no_grad` but with the same train-mode BatchNorm, of the lookup frames (lines 276-285;
//!   all lookup frames of the batch in one pass).
//! - The cost volume ([`super::cost_volume`]) at 96 hypotheses, masked by its confidence,
//!   is concatenated to the current H/4 features and reduced back to their channels by
//!   `reduce_conv`, a 3×3 convolution (zero padding 1, bias) + ReLU (lines 127-131, 301).
//! - `layer2..4` continue from there (lines 303-305); the decoder sees
//!   `[layer0, layer1, layer2, layer3, layer4]`, the current frame's stem and layer1 features
//!   as skips.
//! - The released encoder also builds a `prematching_conv` (1×1, 64 → 16, lines 122-125) that
//!   `forward` never calls; it is left out here (its parameters could never get a gradient).
//!
//! Depth hypotheses come from the caller ([`super::bins::DepthBinTracker`]), because the
//! adaptive range is training state that follows the teacher, not a parameter.

use burn::config::Config;
use burn::module::{Module, RunningState};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};
use scipad_geometry::camera::scale_intrinsics;

use super::bins::{DepthBinTracker, DepthBinning, NUM_DEPTH_BINS};
use super::cost_volume::{build_cost_volume, CostVolume, Lookup};
use super::ManyDepthError;
use crate::depth_decoder::{DepthDecoder, DepthDecoderConfig, NUM_SCALES};
use crate::depth_net::{disp_to_depth, ScaledDisparity, DEFAULT_MAX_DEPTH, DEFAULT_MIN_DEPTH};
use crate::precision::conv2d;
use crate::resnet::{ModelSize, ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

/// The scale of the features the cost volume is built from (H / 2^2).
pub const MATCHING_SCALE: u32 = 2;

/// Configuration of a [`ManyDepthNet`].
#[derive(Config, Debug)]
pub struct ManyDepthNetConfig {
    /// Encoder: ResNet-18 (ManyDepth, SCIPaD) or ResNet-50.
    #[config(default = "ResnetDepth::Resnet18")]
    pub depth: ResnetDepth,
    /// Size preset: `Full` (paper) or `Tiny` (every width / 4; the volume keeps its bins).
    #[config(default = "ModelSize::Full")]
    pub size: ModelSize,
    /// Number of depth hypotheses (96).
    #[config(default = "NUM_DEPTH_BINS")]
    pub num_depth_bins: usize,
    /// How the hypotheses are spread (linear in depth, as released).
    #[config(default = "DepthBinning::Linear")]
    pub binning: DepthBinning,
    /// Depth that disparity 1 maps to (metres).
    #[config(default = "DEFAULT_MIN_DEPTH")]
    pub min_depth: f64,
    /// Depth that disparity 0 maps to (metres); SCIPaD's release uses 80.
    #[config(default = "DEFAULT_MAX_DEPTH")]
    pub max_depth: f64,
}

impl ManyDepthNetConfig {
    /// Encoder configuration (3 input channels).
    pub fn encoder_config(&self) -> ResnetEncoderConfig {
        ResnetEncoderConfig::preset(self.depth, self.size, 3)
    }

    /// Builds the network on `device`.
    ///
    /// # Errors
    /// [`ManyDepthError::Invalid`] for zero depth bins.
    pub fn init(&self, device: &Device) -> Result<ManyDepthNet, ManyDepthError> {
        if self.num_depth_bins == 0 {
            return Err(ManyDepthError::Invalid(
                "ManyDepthNetConfig.num_depth_bins must be at least 1".into(),
            ));
        }
        let encoder_config = self.encoder_config();
        let stages = encoder_config.stage_channels();
        let encoder_channels = [stages[0], stages[1], stages[2], stages[3], stages[4]];
        // PyTorch's default Conv2d initialisation, which ManyDepth's reduce_conv keeps.
        let reduce_conv = Conv2dConfig::new([stages[1] + self.num_depth_bins, stages[1]], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(device);
        let start = DepthBinTracker::default();
        let range = vec![start.min_depth as f32, start.max_depth as f32];
        Ok(ManyDepthNet {
            depth_bin_range: RunningState::new(Tensor::from_data(
                TensorData::new(range, [2]),
                device,
            )),
            encoder: encoder_config.init(device),
            reduce_conv,
            decoder: DepthDecoderConfig::new(encoder_channels)
                .with_decoder_channels(
                    [16, 32, 64, 128, 256].map(|c| c / self.size.width_divisor()),
                )
                .init(device),
            num_depth_bins: self.num_depth_bins,
            binning: self.binning,
            min_depth: self.min_depth,
            max_depth: self.max_depth,
        })
    }
}

/// A frame the current one is matched against.
#[derive(Debug, Clone)]
pub struct LookupFrame {
    /// The frame, `[B, 3, H, W]`, values in [0, 1] (ManyDepth: the colour-augmented previous
    /// frame; the static-frame augmentation puts the un-augmented current frame here).
    pub image: Tensor<4>,
    /// Current camera → lookup camera, `[B, 4, 4]` (the PoseNet's `cam_T_cam`; detached
    /// here). All zeros for a sample means "no frame" (zero-pose augmentation).
    pub pose: Tensor<3>,
}

/// Inputs of [`ManyDepthNet::forward`].
#[derive(Debug, Clone)]
pub struct ManyDepthInput {
    /// The current frame, `[B, 3, H, W]`, values in [0, 1].
    pub image: Tensor<4>,
    /// The frames to match (ManyDepth and SCIPaD: the previous one).
    pub lookups: Vec<LookupFrame>,
    /// Intrinsics at full resolution, `[B, 4, 4]`; scaled to H/4 here.
    pub k: Tensor<3>,
    /// Their inverse at full resolution, `[B, 4, 4]`.
    pub inv_k: Tensor<3>,
    /// Minimum depth hypothesis (metres), e.g. `DepthBinTracker::min_depth`.
    pub min_depth_bin: f64,
    /// Maximum depth hypothesis (metres).
    pub max_depth_bin: f64,
}

/// Outputs of [`ManyDepthNet::forward`].
#[derive(Debug, Clone)]
pub struct ManyDepthOutput {
    /// Sigmoid disparity at scales 0..3, `[B, 1, H / 2^s, W / 2^s]`.
    pub disp: [Tensor<4>; NUM_SCALES],
    /// Decoder features of every scale (for TriDepth's triplet loss), `[B, dec[s], H / 2^s, W / 2^s]`.
    pub features: [Tensor<4>; NUM_SCALES],
    /// The cost volume at H/4 with its confidence and matching depth (no gradient).
    pub cost: CostVolume,
}

/// ManyDepth's multi-frame depth network.
#[derive(Module, Debug)]
pub struct ManyDepthNet {
    /// ResNet encoder; torchvision names, so ImageNet weights load as for DepthNet.
    pub encoder: ResnetEncoder,
    /// 3×3 conv + ReLU from layer1's channels + the bins back to layer1's channels.
    pub reduce_conv: Conv2d,
    /// Monodepth2's depth decoder.
    pub decoder: DepthDecoder,
    /// The adaptive `[min, max]` of the hypotheses ([`DepthBinTracker`]), a running state
    /// like BatchNorm's statistics: saved with the weights, never trained.
    pub depth_bin_range: RunningState<Tensor<1>>,
    /// Number of depth hypotheses.
    pub num_depth_bins: usize,
    /// Spread of the hypotheses.
    #[module(skip)]
    pub binning: DepthBinning,
    /// Depth range of the disparity output.
    pub min_depth: f64,
    /// Depth range of the disparity output.
    pub max_depth: f64,
}

impl ManyDepthNet {
    /// H/4 features: stem, max pool, layer1. Returns `(stem, layer1)`.
    fn matching_features(&self, image: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let stem = self.encoder.forward_stem(image); // [B, w, H/2, W/2]
        let x = self.encoder.maxpool.forward(stem.clone()); // [B, w, H/4, W/4]
        let layer1 = self.encoder.forward_layer(1, x); // [B, enc1, H/4, W/4]
        (stem, layer1)
    }

    /// The current adaptive range (one device-to-host transfer).
    pub fn depth_bin_tracker(&self) -> DepthBinTracker {
        let v: Vec<f32> = self
            .depth_bin_range
            .value_sync()
            .into_data()
            .iter::<f32>()
            .collect();
        DepthBinTracker {
            min_depth: v[0] as f64,
            max_depth: v[1] as f64,
        }
    }

    /// Moves the adaptive range towards the teacher's depth of this step
    /// ([`DepthBinTracker::update_from_teacher`], floored at this network's `min_depth`).
    ///
    /// # Shapes
    /// - `teacher_depth`: `[B, 1, H, W]`, the teacher's full-resolution scale-0 depth
    pub fn record_teacher_depth(&self, teacher_depth: Tensor<4>) {
        let mut tracker = self.depth_bin_tracker();
        tracker.update_from_teacher(teacher_depth, self.min_depth);
        let device = self.depth_bin_range.value().device();
        let range = vec![tracker.min_depth as f32, tracker.max_depth as f32];
        self.depth_bin_range
            .update(Tensor::from_data(TensorData::new(range, [2]), &device));
    }

    /// The hypotheses for `[min, max]` with this network's count and spread.
    pub fn bins(&self, min_depth_bin: f64, max_depth_bin: f64) -> Vec<f32> {
        super::bins::depth_bins(
            min_depth_bin,
            max_depth_bin,
            self.num_depth_bins,
            self.binning,
        )
    }

    /// Predicts disparities for the current frame given the lookup frames and poses.
    ///
    /// # Shapes
    /// - see [`ManyDepthInput`]; H and W multiples of 32 and at least 64
    /// - output: see [`ManyDepthOutput`]
    ///
    /// # Errors
    /// [`ManyDepthError`] for an image the encoder rejects, a lookup or matrix of the wrong
    /// shape, or a depth range that is not `0 < min < max`.
    pub fn forward(&self, input: ManyDepthInput) -> Result<ManyDepthOutput, ManyDepthError> {
        let ManyDepthInput {
            image,
            lookups,
            k,
            inv_k,
            min_depth_bin,
            max_depth_bin,
        } = input;
        self.encoder.check_input(image.dims())?;
        if !(min_depth_bin.is_finite()
            && max_depth_bin.is_finite()
            && 0.0 < min_depth_bin
            && min_depth_bin < max_depth_bin)
        {
            return Err(ManyDepthError::Invalid(format!(
                "depth bins need 0 < min < max, got {min_depth_bin}..{max_depth_bin}"
            )));
        }
        let [b, _, h, w] = image.dims();
        for (i, l) in lookups.iter().enumerate() {
            if l.image.dims() != image.dims() {
                return Err(ManyDepthError::Shape {
                    field: format!("ManyDepthInput.lookups[{i}].image"),
                    expected: format!("{:?}", image.dims()),
                    got: l.image.dims().to_vec(),
                });
            }
        }
        for (name, m) in [("ManyDepthInput.k", &k), ("ManyDepthInput.inv_k", &inv_k)] {
            if m.dims() != [b, 4, 4] {
                return Err(ManyDepthError::Shape {
                    field: name.into(),
                    expected: format!("[{b}, 4, 4]"),
                    got: m.dims().to_vec(),
                });
            }
        }

        let (stem, current) = self.matching_features(image);
        // Lookup frames: the same encoder in the same (train-mode) BatchNorm, all frames in
        // one pass, without gradients.
        let n = lookups.len();
        let lookup_features: Vec<Tensor<4>> = if n == 0 {
            Vec::new()
        } else {
            let images = Tensor::cat(
                lookups.iter().map(|l| l.image.clone().detach()).collect(),
                0,
            );
            let (_, feats) = self.matching_features(images); // [n·B, enc1, H/4, W/4]
            let feats = feats.detach();
            (0..n)
                .map(|i| feats.clone().slice([i * b..(i + 1) * b]))
                .collect()
        };

        // The cost volume outside autodiff, lifted back as a constant.
        let strategy = current.gradient_checkpointing_strategy();
        let k4 = scale_intrinsics(k, MATCHING_SCALE).inner();
        let inv_scale = Tensor::<1>::from_data(
            TensorData::new(vec![4.0f32, 4.0, 1.0, 1.0], [4]),
            &inv_k.device(),
        )
        .reshape([1, 1, 4]);
        // inverse of diag(1/4, 1/4, 1, 1)·K is K⁻¹·diag(4, 4, 1, 1): columns 0 and 1 × 4
        let inv_k4 = (inv_k * inv_scale).inner();
        let lookups_inner: Vec<Lookup> = lookup_features
            .into_iter()
            .zip(&lookups)
            .map(|(features, l)| Lookup {
                features: features.inner(),
                pose: l.pose.clone().detach().inner(),
            })
            .collect();
        let bins = self.bins(min_depth_bin, max_depth_bin);
        let cost = build_cost_volume(
            current.clone().detach().inner(),
            &lookups_inner,
            k4,
            inv_k4,
            &bins,
        )?;
        let lift = |t: Tensor<4>| match strategy {
            Some(s) => Tensor::from_inner(t).with_gradient_checkpointing_strategy(s),
            None => t,
        };
        let cost = CostVolume {
            volume: lift(cost.volume),
            confidence: lift(cost.confidence),
            matching_depth: lift(cost.matching_depth),
        };
        debug_assert_eq!(cost.volume.dims(), [b, self.num_depth_bins, h / 4, w / 4]);

        let post = relu(conv2d(
            &self.reduce_conv,
            Tensor::cat(vec![current.clone(), cost.volume.clone()], 1), // [B, enc1 + D, H/4, W/4]
        )); // [B, enc1, H/4, W/4]
        let l2 = self.encoder.forward_layer(2, post); // [B, enc2, H/8, W/8]
        let l3 = self.encoder.forward_layer(3, l2.clone()); // [B, enc3, H/16, W/16]
        let l4 = self.encoder.forward_layer(4, l3.clone()); // [B, enc4, H/32, W/32]
        let decoded = self
            .decoder
            .forward_with_features(&[stem, current, l2, l3, l4]);
        Ok(ManyDepthOutput {
            disp: decoded.disp,
            features: decoded.features,
            cost,
        })
    }

    /// Converts a disparity with this network's depth range.
    pub fn depth(&self, disp: Tensor<4>) -> ScaledDisparity {
        disp_to_depth(disp, self.min_depth, self.max_depth)
    }
}
