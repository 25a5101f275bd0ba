//! The SCIPaD pose decoder (released `PoseDecoder`): `Conv1x1 c_4 -> 256`, ReLU, global
//! average pooling, `MLP 256 -> 64 -> 6`, times 0.01, read as axis-angle rotation (first three
//! values) and translation (last three). It differs from Monodepth2's decoder (two 3x3
//! convolutions, averaging of the 6-channel map) but returns the same [`PoseOutput`].

use crate::precision::conv2d;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use crate::pose_decoder::{PoseOutput, POSE_OUTPUT_SCALE};

/// Decoder of the fused H/32 features into one relative pose.
#[derive(Module, Debug)]
pub struct ScipadPoseDecoder {
    /// 1x1 convolution `c_4 -> squeeze` (512 -> 256 in the paper).
    pub squeeze: Conv2d,
    /// `squeeze -> hidden` (256 -> 64).
    pub fc1: Linear,
    /// `hidden -> 6`.
    pub fc2: Linear,
}

impl ScipadPoseDecoder {
    /// A decoder for `in_channels` input channels with the given squeeze and hidden widths.
    pub fn new(in_channels: usize, squeeze: usize, hidden: usize, device: &Device) -> Self {
        Self {
            squeeze: Conv2dConfig::new([in_channels, squeeze], [1, 1]).init(device),
            fc1: LinearConfig::new(squeeze, hidden).init(device),
            fc2: LinearConfig::new(hidden, 6).init(device),
        }
    }

    /// # Shapes
    /// - `features`: `[B, c_4, h, w]`
    /// - output: `axisangle`, `translation` `[B, 1, 3]`
    pub fn forward(&self, features: Tensor<4>) -> PoseOutput {
        let [b, _, _, _] = features.dims();
        let x = relu(conv2d(&self.squeeze, features)); // [B, squeeze, h, w]
        let [_, c, _, _] = x.dims();
        let x = x.mean_dim(3).mean_dim(2).reshape([b, c]); // [B, squeeze]
        let x = relu(self.fc1.forward(x)); // [B, hidden]
        let x = self.fc2.forward(x).mul_scalar(POSE_OUTPUT_SCALE); // [B, 6]
        let x = x.reshape([b, 1, 6]); // [B, 1, 6]
        PoseOutput {
            axisangle: x.clone().slice([0..b, 0..1, 0..3]),
            translation: x.slice([0..b, 0..1, 3..6]),
        }
    }
}
