//! DepthNet: ResNet encoder + Monodepth2 depth decoder, and disparity → depth conversion.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::depth_decoder::{DecoderOutput, DepthDecoder, DepthDecoderConfig, NUM_SCALES};
use crate::resnet::{InputSizeError, ModelSize, ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

/// Monodepth2's depth range lower bound, in metres.
pub const DEFAULT_MIN_DEPTH: f64 = 0.1;
/// Monodepth2's depth range upper bound, in metres (SCIPaD's release uses 80).
pub const DEFAULT_MAX_DEPTH: f64 = 100.0;

/// Configuration of a [`DepthNet`].
#[derive(Config, Debug)]
pub struct DepthNetConfig {
    /// Encoder: ResNet-18 (paper) or ResNet-50.
    #[config(default = "ResnetDepth::Resnet18")]
    pub depth: ResnetDepth,
    /// Size preset: `Full` (paper) or `Tiny` (every width / 4).
    #[config(default = "ModelSize::Full")]
    pub size: ModelSize,
    /// Depth that disparity 1 maps to (metres).
    #[config(default = "DEFAULT_MIN_DEPTH")]
    pub min_depth: f64,
    /// Depth that disparity 0 maps to (metres); SCIPaD's release uses 80.
    #[config(default = "DEFAULT_MAX_DEPTH")]
    pub max_depth: f64,
}

impl DepthNetConfig {
    /// Encoder configuration this network uses (3 input channels).
    pub fn encoder_config(&self) -> ResnetEncoderConfig {
        ResnetEncoderConfig::preset(self.depth, self.size, 3)
    }

    /// Decoder channels for the size preset: 16/32/64/128/256 divided by the width divisor.
    pub fn decoder_channels(&self) -> [usize; 5] {
        [16, 32, 64, 128, 256].map(|c| c / self.size.width_divisor())
    }

    /// Builds the network on `device`.
    pub fn init(&self, device: &Device) -> DepthNet {
        let encoder_config = self.encoder_config();
        let stages = encoder_config.stage_channels();
        let encoder_channels = [stages[0], stages[1], stages[2], stages[3], stages[4]];
        DepthNet {
            encoder: encoder_config.init(device),
            decoder: DepthDecoderConfig::new(encoder_channels)
                .with_decoder_channels(self.decoder_channels())
                .init(device),
            min_depth: self.min_depth,
            max_depth: self.max_depth,
        }
    }
}

/// Disparities of one forward pass.
#[derive(Debug, Clone)]
pub struct DepthOutput {
    /// Sigmoid disparity at scales 0..3; scale `s` is `[batch, 1, H / 2^s, W / 2^s]`
    /// (scale 0 = input resolution). Values in (0, 1); see [`disp_to_depth`].
    pub disp: [Tensor<4>; NUM_SCALES],
}

/// DepthNet: a ResNet encoder on one RGB image and Monodepth2's decoder.
#[derive(Module, Debug)]
pub struct DepthNet {
    /// ResNet encoder (3 input channels, all four layers).
    pub encoder: ResnetEncoder,
    /// Monodepth2 depth decoder.
    pub decoder: DepthDecoder,
    /// Depth range used by [`DepthNet::depth`].
    pub min_depth: f64,
    /// Depth range used by [`DepthNet::depth`].
    pub max_depth: f64,
}

impl DepthNet {
    /// Predicts disparities for a batch of images with values in [0, 1].
    ///
    /// # Shapes
    /// - `image`: `[batch, 3, H, W]`, H and W multiples of 32 and at least 64
    /// - output: see [`DepthOutput`]
    ///
    /// # Errors
    /// [`InputSizeError`] for a size that is not a multiple of 32 or a wrong channel count.
    pub fn forward(&self, image: Tensor<4>) -> Result<DepthOutput, InputSizeError> {
        let features = self.encoder.forward(image)?; // 5 stages, H/2 .. H/32
        Ok(DepthOutput {
            disp: self.decoder.forward(&features),
        })
    }

    /// As [`Self::forward`], also returning the decoder features of every scale (for
    /// TriDepth's triplet loss).
    ///
    /// # Errors
    /// As [`Self::forward`].
    pub fn forward_with_features(&self, image: Tensor<4>) -> Result<DecoderOutput, InputSizeError> {
        let features = self.encoder.forward(image)?; // 5 stages, H/2 .. H/32
        Ok(self.decoder.forward_with_features(&features))
    }

    /// Converts a disparity with this network's depth range; see [`disp_to_depth`].
    pub fn depth(&self, disp: Tensor<4>) -> ScaledDisparity {
        disp_to_depth(disp, self.min_depth, self.max_depth)
    }
}

/// A sigmoid disparity mapped into the depth range.
#[derive(Debug, Clone)]
pub struct ScaledDisparity {
    /// `1 / max_depth + (1 / min_depth − 1 / max_depth) · disp`.
    pub scaled_disp: Tensor<4>,
    /// `1 / scaled_disp`, in metres, within [min_depth, max_depth].
    pub depth: Tensor<4>,
}

/// Monodepth2's `disp_to_depth`: maps a sigmoid output in [0, 1] linearly onto inverse depth
/// in [1 / max_depth, 1 / min_depth] and inverts it.
///
/// # Shapes
/// - `disp`: any `[batch, 1, h, w]`; both outputs have the same shape
pub fn disp_to_depth(disp: Tensor<4>, min_depth: f64, max_depth: f64) -> ScaledDisparity {
    let min_disp = 1.0 / max_depth;
    let max_disp = 1.0 / min_depth;
    let scaled_disp = disp.mul_scalar(max_disp - min_disp).add_scalar(min_disp);
    let depth = scaled_disp.clone().recip();
    ScaledDisparity { scaled_disp, depth }
}
