//! The baseline PoseNet: Monodepth2's "separate_resnet" pose network.
//!
//! A ResNet-18 whose conv1 takes the two frames concatenated along channels (6 inputs;
//! Monodepth2's `ResnetEncoder(num_input_images=2)`), followed by the [`PoseDecoder`] with
//! `num_input_features = 1` and `num_frames_to_predict_for = 1`. SCIPaD's PoseNet
//! (`crate::pose_scipad`) replaces this network; it is kept so every experiment can compare
//! against it (paper Table IV).
//!
//! Frame order: Monodepth2 feeds `[frame −1, frame 0]` for source −1 and `[frame 0, frame +1]`
//! for source +1 (temporal order) and inverts the transform for the preceding frame; that
//! convention belongs to the caller (and to `scipad-geometry::pose`).

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

pub use crate::pose_decoder::PoseOutput;
use crate::pose_decoder::{PoseDecoder, PoseDecoderConfig};
use crate::resnet::{InputSizeError, ModelSize, ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

/// Configuration of a [`BaselinePoseNet`].
#[derive(Config, Debug)]
pub struct BaselinePoseNetConfig {
    /// Size preset: `Full` (paper) or `Tiny` (every width / 4).
    #[config(default = "ModelSize::Full")]
    pub size: ModelSize,
    /// Encoder depth; Monodepth2 uses ResNet-18.
    #[config(default = "ResnetDepth::Resnet18")]
    pub depth: ResnetDepth,
}

impl BaselinePoseNetConfig {
    /// Encoder configuration: 6 input channels (two RGB frames).
    pub fn encoder_config(&self) -> ResnetEncoderConfig {
        ResnetEncoderConfig::preset(self.depth, self.size, 6)
    }

    /// Builds the network on `device`.
    pub fn init(&self, device: &Device) -> BaselinePoseNet {
        let encoder_config = self.encoder_config();
        let deepest = *encoder_config
            .stage_channels()
            .last()
            .expect("an encoder has at least one stage");
        BaselinePoseNet {
            encoder: encoder_config.init(device),
            decoder: PoseDecoderConfig::new(deepest)
                .with_hidden_channels(256 / self.size.width_divisor())
                .init(device),
        }
    }
}

/// Monodepth2's pose network on a channel-concatenated frame pair.
#[derive(Module, Debug)]
pub struct BaselinePoseNet {
    /// ResNet with a 6-channel conv1.
    pub encoder: ResnetEncoder,
    /// Pose decoder on the deepest encoder stage.
    pub decoder: PoseDecoder,
}

impl BaselinePoseNet {
    /// Predicts the relative pose of a channel-concatenated pair (values in [0, 1]).
    ///
    /// # Shapes
    /// - `pair`: `[batch, 6, H, W]`, H and W multiples of 32 and at least 64
    /// - output: `axisangle`, `translation`: `[batch, 1, 3]`
    ///
    /// # Errors
    /// [`InputSizeError`] for a size that is not a multiple of 32 or a wrong channel count.
    pub fn forward(&self, pair: Tensor<4>) -> Result<PoseOutput, InputSizeError> {
        let mut features = self.encoder.forward(pair)?; // 5 stages, deepest [b, 512, H/32, W/32]
        let deepest = features.pop().expect("the encoder returns five stages");
        Ok(self.decoder.forward(&[deepest]))
    }

    /// Concatenates `first` and `second` along channels (in that order) and predicts.
    ///
    /// # Shapes
    /// - `first`, `second`: `[batch, 3, H, W]`
    /// - output: `[batch, 1, 3]` each
    pub fn forward_pair(
        &self,
        first: Tensor<4>,
        second: Tensor<4>,
    ) -> Result<PoseOutput, InputSizeError> {
        self.forward(Tensor::cat(vec![first, second], 1)) // [b, 6, H, W]
    }
}
