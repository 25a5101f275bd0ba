//! torchvision-compatible ResNet-18 / ResNet-50 encoders.
//!
//! The module tree mirrors torchvision's `ResNet` so that ImageNet weights map onto it by
//! name: `conv1`, `bn1`, `layer1` .. `layer4` (each a `Vec` of blocks, indexed `0..n` exactly
//! like torchvision's `nn.Sequential`), and inside every block `conv1`/`bn1`/`conv2`/`bn2`
//! (plus `conv3`/`bn3` for Bottleneck) and `downsample.0` (1×1 conv) / `downsample.1` (batch
//! norm). The only names burn cannot match are batch norm's `weight`/`bias`, which burn calls
//! `gamma`/`beta`; [`crate::pretrained`] maps them. torchvision's `fc` head is not built: the
//! encoders return their stage features, as Monodepth2's `ResnetEncoder` does.
//!
//! Conventions (torchvision "v1.5"): conv1 is 7×7 stride 2 padding 3 without bias, followed
//! by a 3×3 stride-2 max pool with padding 1; the Bottleneck's stride sits on its 3×3 conv;
//! convolutions are initialised Kaiming-normal (fan-out, ReLU gain) and batch norms at γ = 1,
//! β = 0, as torchvision and Monodepth2 do.

use crate::precision::conv2d;
use crate::sync_bn::batch_norm;
use burn::config::Config;
use burn::module::{Initializer, Module};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Mean subtracted from every input channel before the first convolution (Monodepth2).
pub const INPUT_MEAN: f64 = 0.45;
/// Standard deviation every input channel is divided by (Monodepth2).
pub const INPUT_STD: f64 = 0.225;

/// Size preset shared by every network of the crate.
///
/// `Full` is the paper's architecture. `Tiny` is the same architecture (every layer, block
/// and branch present) with a quarter of the channels everywhere, so systems tests and CI run
/// the real code paths quickly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ModelSize {
    /// Paper size: ResNet base width 64, decoder channels 16/32/64/128/256.
    Full,
    /// A quarter of every width: ResNet base width 16, decoder channels 4/8/16/32/64.
    Tiny,
}

impl ModelSize {
    /// Channel divisor relative to the paper's architecture.
    pub fn width_divisor(self) -> usize {
        match self {
            ModelSize::Full => 1,
            ModelSize::Tiny => 4,
        }
    }

    /// ResNet base width (channels of conv1 and of layer1's 3×3 convolutions).
    pub fn resnet_base_width(self) -> usize {
        64 / self.width_divisor()
    }

    /// Parses `full` / `tiny` (case-insensitive), e.g. from a CLI flag or a config file.
    pub fn parse(text: &str) -> Result<Self, String> {
        match text.to_ascii_lowercase().as_str() {
            "full" => Ok(ModelSize::Full),
            "tiny" => Ok(ModelSize::Tiny),
            other => Err(format!(
                "unknown model size `{other}`: expected `full` or `tiny`"
            )),
        }
    }
}

impl core::fmt::Display for ModelSize {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            ModelSize::Full => "full",
            ModelSize::Tiny => "tiny",
        })
    }
}

/// Which ResNet: the block type and the number of blocks per layer.
#[derive(Config, Debug, Copy, PartialEq, Eq)]
pub enum ResnetDepth {
    /// BasicBlock ×[2, 2, 2, 2], expansion 1: stage channels w, w, 2w, 4w, 8w.
    Resnet18,
    /// Bottleneck ×[3, 4, 6, 3], expansion 4: stage channels w, 4w, 8w, 16w, 32w.
    Resnet50,
}

impl ResnetDepth {
    /// Number of residual blocks in layer1..layer4.
    pub fn blocks_per_layer(self) -> [usize; 4] {
        match self {
            ResnetDepth::Resnet18 => [2, 2, 2, 2],
            ResnetDepth::Resnet50 => [3, 4, 6, 3],
        }
    }

    /// Output channels of a block relative to its "planes" (torchvision's `expansion`).
    pub fn expansion(self) -> usize {
        match self {
            ResnetDepth::Resnet18 => 1,
            ResnetDepth::Resnet50 => 4,
        }
    }
}

/// Error for an input the networks cannot process.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InputSizeError {
    /// Height and width must be multiples of the network's total stride.
    #[error(
        "input of {height}x{width} pixels is not supported by {network}: height and width must be \
         multiples of {multiple} (e.g. 192x640 or 320x1024)"
    )]
    NotMultiple {
        /// Network that rejected the input.
        network: &'static str,
        /// Input height.
        height: usize,
        /// Input width.
        width: usize,
        /// Required multiple.
        multiple: usize,
    },
    /// Inputs so small that the deepest feature map would be 1 pixel, which reflection
    /// padding cannot handle.
    #[error(
        "input of {height}x{width} pixels is too small for {network}: height and width must be at \
         least {minimum}"
    )]
    TooSmall {
        /// Network that rejected the input.
        network: &'static str,
        /// Input height.
        height: usize,
        /// Input width.
        width: usize,
        /// Minimum side length.
        minimum: usize,
    },
    /// Wrong number of input channels.
    #[error("{network} expects {expected} input channels, got {got}")]
    Channels {
        /// Network that rejected the input.
        network: &'static str,
        /// Channels the network was built for.
        expected: usize,
        /// Channels of the input.
        got: usize,
    },
}

/// Checks that `height` and `width` are positive multiples of `multiple` and at least
/// `2 * multiple` (so the deepest map is at least 2×2, which reflection padding requires).
pub fn check_input_size(
    network: &'static str,
    height: usize,
    width: usize,
    multiple: usize,
) -> Result<(), InputSizeError> {
    if !height.is_multiple_of(multiple)
        || !width.is_multiple_of(multiple)
        || height == 0
        || width == 0
    {
        return Err(InputSizeError::NotMultiple {
            network,
            height,
            width,
            multiple,
        });
    }
    let minimum = 2 * multiple;
    if height < minimum || width < minimum {
        return Err(InputSizeError::TooSmall {
            network,
            height,
            width,
            minimum,
        });
    }
    Ok(())
}

/// Configuration of a [`ResnetEncoder`].
#[derive(Config, Debug)]
pub struct ResnetEncoderConfig {
    /// ResNet-18 (BasicBlock) or ResNet-50 (Bottleneck).
    #[config(default = "ResnetDepth::Resnet18")]
    pub depth: ResnetDepth,
    /// Input channels of conv1: 3 for one RGB image, 6 for a channel-concatenated pair.
    #[config(default = 3)]
    pub in_channels: usize,
    /// Base width: 64 as in the paper, 16 for the `tiny` preset.
    #[config(default = 64)]
    pub base_width: usize,
    /// How many residual layers to build (1..=4). The frozen ResNet-50 of SCIPaD's PoseNet
    /// only uses features down to layer3, so `3` skips layer4's parameters and compute.
    #[config(default = 4)]
    pub num_layers: usize,
    /// Apply (x − 0.45) / 0.225 to the input before conv1.
    #[config(default = true)]
    pub normalize_input: bool,
    /// Keep the final ReLU of each layer's last block (torchvision). SCIPaD's released code
    /// strips it in the frozen branch; `false` reproduces that.
    #[config(default = true)]
    pub last_block_relu: bool,
}

impl ResnetEncoderConfig {
    /// Configuration for the given depth and size preset, with `in_channels` inputs.
    pub fn preset(depth: ResnetDepth, size: ModelSize, in_channels: usize) -> Self {
        Self::new()
            .with_depth(depth)
            .with_base_width(size.resnet_base_width())
            .with_in_channels(in_channels)
    }

    /// Output channels of every stage the encoder returns: `[conv1, layer1, .., layerN]`.
    pub fn stage_channels(&self) -> Vec<usize> {
        let e = self.depth.expansion();
        let w = self.base_width;
        let mut out = vec![w];
        for i in 0..self.num_layers.clamp(1, 4) {
            out.push(w * (1 << i) * e);
        }
        out
    }

    /// Builds the encoder on `device`.
    ///
    /// `num_layers` is clamped into 1..=4 and `in_channels`/`base_width` must be positive
    /// (burn's layers panic otherwise, so callers pass validated configurations).
    pub fn init(&self, device: &Device) -> ResnetEncoder {
        let w = self.base_width;
        let conv1 = Conv2dConfig::new([self.in_channels, w], [7, 7])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(3, 3, 3, 3))
            .with_bias(false)
            .with_initializer(kaiming_fan_out())
            .init(device);
        let bn1 = BatchNormConfig::new(w).init(device);
        let maxpool = MaxPool2dConfig::new([3, 3])
            .with_strides([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init();

        let num_layers = self.num_layers.clamp(1, 4);
        let blocks = self.depth.blocks_per_layer();
        let expansion = self.depth.expansion();
        let mut in_planes = w;
        let mut layers: Vec<Vec<ResidualBlock>> = Vec::with_capacity(num_layers);
        for (i, &n_blocks) in blocks.iter().enumerate().take(num_layers) {
            let planes = w << i;
            let stride = if i == 0 { 1 } else { 2 };
            let mut layer = Vec::with_capacity(n_blocks);
            for b in 0..n_blocks {
                let block_stride = if b == 0 { stride } else { 1 };
                layer.push(ResidualBlock::new(
                    self.depth,
                    in_planes,
                    planes,
                    block_stride,
                    device,
                ));
                in_planes = planes * expansion;
            }
            layers.push(layer);
        }
        let mut layers = layers.into_iter();

        ResnetEncoder {
            conv1,
            bn1,
            maxpool,
            layer1: layers.next().unwrap_or_default(),
            layer2: layers.next(),
            layer3: layers.next(),
            layer4: layers.next(),
            in_channels: self.in_channels,
            normalize_input: self.normalize_input,
            last_block_relu: self.last_block_relu,
        }
    }
}

/// torchvision's `kaiming_normal_(mode="fan_out", nonlinearity="relu")`.
fn kaiming_fan_out() -> Initializer {
    Initializer::KaimingNormal {
        gain: core::f64::consts::SQRT_2,
        fan_out_only: true,
    }
}

fn conv(in_c: usize, out_c: usize, kernel: usize, stride: usize, device: &Device) -> Conv2d {
    let pad = kernel / 2;
    Conv2dConfig::new([in_c, out_c], [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .with_bias(false)
        .with_initializer(kaiming_fan_out())
        .init(device)
}

/// One residual block: torchvision's `BasicBlock` (no `conv3`/`bn3`) or `Bottleneck`.
///
/// A single struct serves both so that the field names are exactly torchvision's and layers
/// stay a plain `Vec` (a Rust enum would insert its variant name into every parameter path).
#[derive(Module, Debug)]
pub struct ResidualBlock {
    /// BasicBlock: 3×3 (stride s). Bottleneck: 1×1 reduction.
    pub conv1: Conv2d,
    /// Batch norm after conv1.
    pub bn1: BatchNorm,
    /// BasicBlock: 3×3. Bottleneck: 3×3 (stride s).
    pub conv2: Conv2d,
    /// Batch norm after conv2.
    pub bn2: BatchNorm,
    /// Bottleneck only: 1×1 expansion to 4× planes.
    pub conv3: Option<Conv2d>,
    /// Bottleneck only: batch norm after conv3.
    pub bn3: Option<BatchNorm>,
    /// Projection shortcut (1×1 conv stride s, batch norm) where the shape changes; the
    /// tuple's indices give torchvision's names `downsample.0` / `downsample.1`.
    pub downsample: Option<(Conv2d, BatchNorm)>,
}

impl ResidualBlock {
    fn new(
        depth: ResnetDepth,
        in_planes: usize,
        planes: usize,
        stride: usize,
        device: &Device,
    ) -> Self {
        let out_planes = planes * depth.expansion();
        let downsample = (stride != 1 || in_planes != out_planes).then(|| {
            (
                conv(in_planes, out_planes, 1, stride, device),
                BatchNormConfig::new(out_planes).init(device),
            )
        });
        match depth {
            ResnetDepth::Resnet18 => Self {
                conv1: conv(in_planes, planes, 3, stride, device),
                bn1: BatchNormConfig::new(planes).init(device),
                conv2: conv(planes, planes, 3, 1, device),
                bn2: BatchNormConfig::new(planes).init(device),
                conv3: None,
                bn3: None,
                downsample,
            },
            ResnetDepth::Resnet50 => Self {
                conv1: conv(in_planes, planes, 1, 1, device),
                bn1: BatchNormConfig::new(planes).init(device),
                conv2: conv(planes, planes, 3, stride, device),
                bn2: BatchNormConfig::new(planes).init(device),
                conv3: Some(conv(planes, out_planes, 1, 1, device)),
                bn3: Some(BatchNormConfig::new(out_planes).init(device)),
                downsample,
            },
        }
    }

    /// # Shapes
    /// - `x`: `[batch, in_planes, h, w]`
    /// - output: `[batch, planes * expansion, h / stride, w / stride]`
    ///
    /// `final_relu = false` leaves out the ReLU after the residual sum (SCIPaD's released
    /// frozen branch does this on each layer's last block).
    pub fn forward(&self, x: Tensor<4>, final_relu: bool) -> Tensor<4> {
        let identity = match &self.downsample {
            Some((conv, bn)) => batch_norm(bn, conv2d(conv, x.clone())),
            None => x.clone(),
        };
        let out = relu(batch_norm(&self.bn1, conv2d(&self.conv1, x)));
        let out = batch_norm(&self.bn2, conv2d(&self.conv2, out));
        let out = match (&self.conv3, &self.bn3) {
            (Some(conv3), Some(bn3)) => batch_norm(bn3, conv2d(conv3, relu(out))),
            _ => out,
        };
        let out = out + identity;
        if final_relu {
            relu(out)
        } else {
            out
        }
    }
}

/// ResNet encoder returning the features of every stage.
#[derive(Module, Debug)]
pub struct ResnetEncoder {
    /// 7×7 stride-2 stem convolution.
    pub conv1: Conv2d,
    /// Stem batch norm.
    pub bn1: BatchNorm,
    /// 3×3 stride-2 max pool between the stem and layer1.
    pub maxpool: MaxPool2d,
    /// Stride 1 (after the max pool): H/4.
    pub layer1: Vec<ResidualBlock>,
    /// Stride 2: H/8.
    pub layer2: Option<Vec<ResidualBlock>>,
    /// Stride 2: H/16.
    pub layer3: Option<Vec<ResidualBlock>>,
    /// Stride 2: H/32. Absent when built with `num_layers < 4`.
    pub layer4: Option<Vec<ResidualBlock>>,
    /// Input channels conv1 was built for.
    pub in_channels: usize,
    /// Whether the input is normalised with (x − 0.45) / 0.225.
    pub normalize_input: bool,
    /// Whether each layer's last block ends in a ReLU.
    pub last_block_relu: bool,
}

impl ResnetEncoder {
    /// Number of residual layers built (1..=4).
    pub fn num_layers(&self) -> usize {
        1 + [&self.layer2, &self.layer3, &self.layer4]
            .iter()
            .filter(|l| l.is_some())
            .count()
    }

    /// Output stride of the deepest stage: the input size must be a multiple of it.
    pub fn total_stride(&self) -> usize {
        1 << (self.num_layers() + 1)
    }

    /// Channels of every returned stage, `[conv1, layer1, ..]`.
    pub fn stage_channels(&self) -> Vec<usize> {
        let mut out = vec![self.bn1.gamma.dims()[0]];
        for layer in self.layers() {
            let last = layer.last().expect("a ResNet layer has at least one block");
            let bn = last.bn3.as_ref().unwrap_or(&last.bn2);
            out.push(bn.gamma.dims()[0]);
        }
        out
    }

    fn layers(&self) -> impl Iterator<Item = &Vec<ResidualBlock>> {
        core::iter::once(&self.layer1).chain(
            [&self.layer2, &self.layer3, &self.layer4]
                .into_iter()
                .flatten(),
        )
    }

    /// Checks an input shape `[batch, channels, height, width]` against this encoder.
    pub fn check_input(&self, dims: [usize; 4]) -> Result<(), InputSizeError> {
        let [_, c, h, w] = dims;
        if c != self.in_channels {
            return Err(InputSizeError::Channels {
                network: "ResnetEncoder",
                expected: self.in_channels,
                got: c,
            });
        }
        check_input_size("ResnetEncoder", h, w, self.total_stride())
    }

    /// Runs the encoder, returning `[relu(bn1(conv1)), layer1, .., layerN]`.
    ///
    /// Input values are expected in [0, 1]; normalisation happens here when configured.
    ///
    /// # Shapes
    /// - `x`: `[batch, in_channels, H, W]`, H and W multiples of [`Self::total_stride`]
    /// - output `i`: `[batch, stage_channels[i], H / 2^(i+1), W / 2^(i+1)]`
    ///
    /// # Errors
    /// [`InputSizeError`] for a wrong channel count or a size that is not a multiple of the
    /// total stride.
    pub fn forward(&self, x: Tensor<4>) -> Result<Vec<Tensor<4>>, InputSizeError> {
        self.check_input(x.dims())?;
        let mut features = Vec::with_capacity(1 + self.num_layers());
        let stem = self.forward_stem(x); // [b, w, H/2, W/2]
        let mut x = self.maxpool.forward(stem.clone()); // [b, w, H/4, W/4]
        features.push(stem);
        for layer in 1..=self.num_layers() {
            // layer k > 1 halves the size in its first block: [b, c_k, H/2^(k+1), ..]
            x = self.forward_layer(layer, x);
            features.push(x.clone());
        }
        Ok(features)
    }

    /// The stem alone: input normalisation (when configured), conv1, bn1, ReLU, without
    /// the max pool. For networks that insert something between stages (ManyDepth's cost
    /// volume after layer1); the input is not checked here, see [`Self::check_input`].
    ///
    /// # Shapes
    /// - `x`: `[batch, in_channels, H, W]`; output: `[batch, stage_channels[0], H/2, W/2]`
    pub fn forward_stem(&self, x: Tensor<4>) -> Tensor<4> {
        let x = if self.normalize_input {
            x.sub_scalar(INPUT_MEAN).div_scalar(INPUT_STD)
        } else {
            x
        };
        relu(batch_norm(&self.bn1, conv2d(&self.conv1, x)))
    }

    /// Residual layer `layer` (1..=4) alone; layer 1 expects the max-pooled stem.
    ///
    /// # Shapes
    /// - `x`: `[batch, stage_channels[layer - 1], h, w]`
    /// - output: `[batch, stage_channels[layer], h, w]` for layer 1, `h/2, w/2` after
    ///
    /// # Panics
    /// If `layer` is 0 or larger than [`Self::num_layers`].
    pub fn forward_layer(&self, layer: usize, mut x: Tensor<4>) -> Tensor<4> {
        let blocks = self
            .layers()
            .nth(
                layer
                    .checked_sub(1)
                    .expect("ResNet layers are numbered from 1"),
            )
            .unwrap_or_else(|| panic!("this ResNet has no layer{layer}"));
        let last = blocks.len() - 1;
        for (b, block) in blocks.iter().enumerate() {
            x = block.forward(x, b != last || self.last_block_relu);
        }
        x
    }
}
