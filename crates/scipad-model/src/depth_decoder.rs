//! Monodepth2's `DepthDecoder`: a U-Net decoder from ResNet stage features to sigmoid
//! disparities at four scales.
//!
//! Layout (Monodepth2 `networks/depth_decoder.py`), for decoder level `i = 4, 3, 2, 1, 0`:
//! `x = upconv_0[i](x)`, nearest ×2 upsampling, concatenation with the encoder stage `i − 1`
//! (skip, for `i > 0`), `x = upconv_1[i](x)`, and for `i ∈ {0, 1, 2, 3}` a disparity head
//! `sigmoid(dispconv[i](x))`. Every conv is a 3×3 convolution over a 1-pixel reflection pad
//! (Monodepth2's `Conv3x3(use_refl=True)`); the blocks add an ELU (α = 1).
//!
//! Scale `s` disparity has size `H / 2^s`: level 0 is upsampled from the H/2 stem features,
//! so it is at full input resolution.

use crate::precision::conv2d;
use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};

/// Number of disparity scales the decoder outputs (0 = full resolution .. 3 = 1/8).
pub const NUM_SCALES: usize = 4;

/// A 3×3 convolution over a 1-pixel reflection pad, preserving the spatial size.
///
/// burn's `Conv2d` has no reflection padding mode, so the input is padded with
/// `PadMode::Reflect` (PyTorch's `nn.ReflectionPad2d`: the edge pixel is not repeated) and the
/// convolution runs without padding.
#[derive(Module, Debug)]
pub struct ReflectConv3x3 {
    /// The unpadded 3×3 convolution, with bias.
    pub conv: Conv2d,
}

impl ReflectConv3x3 {
    /// Builds a `in_channels → out_channels` layer.
    pub fn new(in_channels: usize, out_channels: usize, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([in_channels, out_channels], [3, 3]).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, in, h, w]` with h, w ≥ 2
    /// - output: `[batch, out, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = x.pad([(1, 1), (1, 1)], PadMode::Reflect); // [b, in, h+2, w+2]
        conv2d(&self.conv, x) // [b, out, h, w]
    }
}

/// Monodepth2's `ConvBlock`: reflection-padded 3×3 conv followed by ELU.
#[derive(Module, Debug)]
pub struct ConvBlock {
    /// The convolution.
    pub conv: ReflectConv3x3,
}

impl ConvBlock {
    /// Builds a `in_channels → out_channels` block.
    pub fn new(in_channels: usize, out_channels: usize, device: &Device) -> Self {
        Self {
            conv: ReflectConv3x3::new(in_channels, out_channels, device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, in, h, w]`; output: `[batch, out, h, w]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        elu(self.conv.forward(x))
    }
}

/// ELU with α = 1 (PyTorch's `nn.ELU`), written so that its gradient stays finite.
///
/// burn 0.22's `activation::elu` computes `exp(x)` everywhere and keeps it only where
/// `x ≤ 0` (`mask_where`): above x ≈ 88.7 that `exp` is infinite in float32, and although
/// the forward value is right, the backward pass multiplies the masked-out zero gradient by
/// it, 0 · ∞ = NaN. One such activation turns the gradient of everything before it into NaN
/// (session 18: every full-size GPU run, after 100–700 steps). Here the exponential only
/// sees `x` with its positive values zeroed. Only the ops burn's own ELU uses (a
/// comparison, `exp`, `mask_where`) plus `mask_fill`: session 18's first fix, `relu(x) +
/// exp(min(x, 0)) − 1`, stopped a CUDA run from learning for a reason not found (elementwise
/// it agreed with flex on cubecl's fused CPU backend), so this one stays as close to burn's
/// as it can.
pub fn elu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let positive = x.clone().greater_elem(0.0);
    let scaled = x
        .clone()
        .mask_fill(positive.clone(), 0.0)
        .exp()
        .sub_scalar(1.0);
    scaled.mask_where(positive, x)
}

/// Nearest-neighbour ×2 upsampling, each pixel copied into a 2×2 block.
///
/// Identical to PyTorch's `F.interpolate(x, scale_factor=2, mode="nearest")` (no
/// align-corners question arises for an exact integer factor). Written with reshape and
/// expand so it has the same gradient (a 2×2 sum) on every backend.
///
/// # Shapes
/// - `x`: `[batch, c, h, w]`; output: `[batch, c, 2h, 2w]`
pub fn upsample_nearest_x2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1]) // [b, c, h, 1, w, 1]
        .expand([b, c, h, 2, w, 2]) // [b, c, h, 2, w, 2]
        .reshape([b, c, 2 * h, 2 * w]) // [b, c, 2h, 2w]
}

/// Configuration of a [`DepthDecoder`].
#[derive(Config, Debug)]
pub struct DepthDecoderConfig {
    /// Channels of the five encoder stages, `[conv1, layer1, layer2, layer3, layer4]`
    /// (64, 64, 128, 256, 512 for ResNet-18).
    pub encoder_channels: [usize; 5],
    /// Decoder channels per level 0..4 (Monodepth2: 16, 32, 64, 128, 256).
    #[config(default = "[16, 32, 64, 128, 256]")]
    pub decoder_channels: [usize; 5],
    /// Concatenate encoder features into the decoder (U-Net skips), as Monodepth2 does.
    #[config(default = true)]
    pub use_skips: bool,
}

impl DepthDecoderConfig {
    /// Builds the decoder on `device`.
    pub fn init(&self, device: &Device) -> DepthDecoder {
        let enc = self.encoder_channels;
        let dec = self.decoder_channels;
        // Indexed by level i = 0..4 (built in that order; run from 4 down to 0).
        let upconv_0 = (0..5)
            .map(|i| {
                let in_c = if i == 4 { enc[4] } else { dec[i + 1] };
                ConvBlock::new(in_c, dec[i], device)
            })
            .collect();
        let upconv_1 = (0..5)
            .map(|i| {
                let skip = if self.use_skips && i > 0 {
                    enc[i - 1]
                } else {
                    0
                };
                ConvBlock::new(dec[i] + skip, dec[i], device)
            })
            .collect();
        let dispconv = (0..NUM_SCALES)
            .map(|s| ReflectConv3x3::new(dec[s], 1, device))
            .collect();
        DepthDecoder {
            upconv_0,
            upconv_1,
            dispconv,
            use_skips: self.use_skips,
        }
    }
}

/// Disparities and the decoder features they were computed from.
#[derive(Debug, Clone)]
pub struct DecoderOutput {
    /// Sigmoid disparity at scales 0..3, `[batch, 1, H / 2^s, W / 2^s]`.
    pub disp: [Tensor<4>; NUM_SCALES],
    /// The output of level `s`'s second block (`upconv_1[s]`), the input of its disparity
    /// head, `[batch, dec[s], H / 2^s, W / 2^s]`.
    pub features: [Tensor<4>; NUM_SCALES],
}

/// Monodepth2's depth decoder.
#[derive(Module, Debug)]
pub struct DepthDecoder {
    /// First block of each level `i` (index = level 0..4).
    pub upconv_0: Vec<ConvBlock>,
    /// Second block of each level, after upsampling and the skip concatenation.
    pub upconv_1: Vec<ConvBlock>,
    /// Disparity heads for scales 0..3.
    pub dispconv: Vec<ReflectConv3x3>,
    /// Whether encoder features are concatenated in.
    pub use_skips: bool,
}

impl DepthDecoder {
    /// Decodes the five encoder stages into four sigmoid disparities.
    ///
    /// # Shapes
    /// - `features[k]`: `[batch, enc[k], H / 2^(k+1), W / 2^(k+1)]`, k = 0..4
    /// - output `[s]`: `[batch, 1, H / 2^s, W / 2^s]`, s = 0..3, values in (0, 1)
    ///
    /// # Panics
    /// If `features` does not hold five stages; [`crate::depth_net::DepthNet`] guarantees it.
    pub fn forward(&self, features: &[Tensor<4>]) -> [Tensor<4>; NUM_SCALES] {
        self.forward_with_features(features).disp
    }

    /// As [`Self::forward`], also returning each level's features before its disparity head
    /// (TriDepth's `d_feature`, what its triplet loss pulls apart across semantic edges).
    ///
    /// # Shapes
    /// - `features`: as [`Self::forward`]
    /// - output `disp[s]`: as [`Self::forward`]; `features[s]`: `[batch, dec[s], H / 2^s, W / 2^s]`
    ///
    /// # Panics
    /// If `features` does not hold five stages.
    pub fn forward_with_features(&self, features: &[Tensor<4>]) -> DecoderOutput {
        assert_eq!(
            features.len(),
            5,
            "DepthDecoder needs the five ResNet stages"
        );
        let mut x = features[4].clone(); // [b, enc4, H/32, W/32]
        let mut disps: [Option<Tensor<4>>; NUM_SCALES] = Default::default();
        let mut levels: [Option<Tensor<4>>; NUM_SCALES] = Default::default();
        for i in (0..5).rev() {
            x = self.upconv_0[i].forward(x); // [b, dec_i, H/2^(i+2), ..]
            x = upsample_nearest_x2(x); // [b, dec_i, H/2^(i+1)... → H/2^i, ..]
            if self.use_skips && i > 0 {
                x = Tensor::cat(vec![x, features[i - 1].clone()], 1); // [b, dec_i + enc_{i-1}, ..]
            }
            x = self.upconv_1[i].forward(x); // [b, dec_i, H/2^i, W/2^i]
            if i < NUM_SCALES {
                disps[i] = Some(sigmoid(self.dispconv[i].forward(x.clone()))); // [b, 1, H/2^i, ..]
                levels[i] = Some(x.clone());
            }
        }
        let expect =
            |d: Option<Tensor<4>>| d.expect("every scale 0..3 is produced by the loop above");
        DecoderOutput {
            disp: disps.map(expect),
            features: levels.map(expect),
        }
    }
}
