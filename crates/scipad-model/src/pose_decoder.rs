//! Monodepth2's `PoseDecoder` (`networks/pose_decoder.py`).
//!
//! From the deepest encoder stage of each input: `squeeze` (1×1 conv to 256, ReLU), the
//! squeezed maps of all inputs concatenated, `pose_0` and `pose_1` (3×3 convs, padding 1,
//! ReLU), `pose_2` (1×1 conv to 6 · frames), a spatial mean, × 0.01, read per frame as
//! axis-angle rotation (first three) and translation (last three).

use crate::precision::conv2d;
use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// Scale Monodepth2 applies to the raw pose output so the initial motion is small.
pub const POSE_OUTPUT_SCALE: f64 = 0.01;

/// Configuration of a [`PoseDecoder`].
#[derive(Config, Debug)]
pub struct PoseDecoderConfig {
    /// Channels of the deepest encoder stage (512 for ResNet-18).
    pub encoder_channels: usize,
    /// How many encoder outputs are concatenated after squeezing (1 in "separate_resnet"
    /// mode, where the pair is already concatenated at the input).
    #[config(default = 1)]
    pub num_input_features: usize,
    /// How many relative poses are predicted (1: the pair's transform).
    #[config(default = 1)]
    pub num_frames_to_predict_for: usize,
    /// Width of the squeeze and pose convolutions (256 in Monodepth2; 64 for `tiny`).
    #[config(default = 256)]
    pub hidden_channels: usize,
    /// Stride of `pose_0` / `pose_1` (1 in Monodepth2).
    #[config(default = 1)]
    pub stride: usize,
}

impl PoseDecoderConfig {
    /// Builds the decoder on `device`.
    pub fn init(&self, device: &Device) -> PoseDecoder {
        let h = self.hidden_channels;
        let s = self.stride;
        let conv3 = |in_c: usize| {
            Conv2dConfig::new([in_c, h], [3, 3])
                .with_stride([s, s])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                .init(device)
        };
        PoseDecoder {
            squeeze: Conv2dConfig::new([self.encoder_channels, h], [1, 1]).init(device),
            pose_0: conv3(self.num_input_features * h),
            pose_1: conv3(h),
            pose_2: Conv2dConfig::new([h, 6 * self.num_frames_to_predict_for], [1, 1]).init(device),
            num_input_features: self.num_input_features,
            num_frames_to_predict_for: self.num_frames_to_predict_for,
        }
    }
}

/// Relative camera motion as Monodepth2 predicts it.
#[derive(Debug, Clone)]
pub struct PoseOutput {
    /// Axis-angle rotation (direction = axis, norm = angle in radians): `[batch, frames, 3]`.
    pub axisangle: Tensor<3>,
    /// Translation: `[batch, frames, 3]` (in the depth network's units).
    pub translation: Tensor<3>,
}

/// Monodepth2's pose decoder.
#[derive(Module, Debug)]
pub struct PoseDecoder {
    /// 1×1 conv from the encoder's deepest stage to the hidden width.
    pub squeeze: Conv2d,
    /// 3×3 conv over the concatenated squeezed features.
    pub pose_0: Conv2d,
    /// 3×3 conv.
    pub pose_1: Conv2d,
    /// 1×1 conv to 6 values per predicted frame.
    pub pose_2: Conv2d,
    /// Number of concatenated inputs.
    pub num_input_features: usize,
    /// Number of predicted poses.
    pub num_frames_to_predict_for: usize,
}

impl PoseDecoder {
    /// # Shapes
    /// - `last_features[k]`: `[batch, encoder_channels, h, w]`, `num_input_features` of them
    ///   (the deepest stage of each encoder run)
    /// - output: `axisangle`, `translation`: `[batch, num_frames_to_predict_for, 3]`
    ///
    /// # Panics
    /// If the number of inputs differs from `num_input_features` (a programming error:
    /// the networks built here always pass the right number).
    pub fn forward(&self, last_features: &[Tensor<4>]) -> PoseOutput {
        assert_eq!(
            last_features.len(),
            self.num_input_features,
            "PoseDecoder was built for {} inputs",
            self.num_input_features
        );
        let squeezed: Vec<Tensor<4>> = last_features
            .iter()
            .map(|f| relu(conv2d(&self.squeeze, f.clone()))) // [b, hidden, h, w]
            .collect();
        let x = Tensor::cat(squeezed, 1); // [b, n_in * hidden, h, w]
        let x = relu(conv2d(&self.pose_0, x)); // [b, hidden, h, w]
        let x = relu(conv2d(&self.pose_1, x)); // [b, hidden, h, w]
        let x = conv2d(&self.pose_2, x); // [b, 6 * frames, h, w]
        let [b, _, _, _] = x.dims();
        let frames = self.num_frames_to_predict_for;
        let x = x.mean_dim(3).mean_dim(2); // [b, 6 * frames, 1, 1]
        let x = x.reshape([b, frames, 6]).mul_scalar(POSE_OUTPUT_SCALE); // [b, frames, 6]
        PoseOutput {
            axisangle: x.clone().slice([0..b, 0..frames, 0..3]), // [b, frames, 3]
            translation: x.slice([0..b, 0..frames, 3..6]),       // [b, frames, 3]
        }
    }
}
