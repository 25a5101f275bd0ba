//! The frozen feature branch: a ResNet-50 (stopped after layer3) run on each frame on its own,
//! giving the H/4, H/8, H/16 features (256 / 512 / 1024 channels at full size) that CAFFE
//! matches. The features are returned as they leave each stage; CAFFE L2-normalises them over
//! channels (eq. 1), unless the "w/o feature normalization" ablation is on.
//!
//! # Frozen means inference mode, outside autodiff
//! In [`FrozenMode::Frozen`] (the default) the branch runs on the inner (non-autodiff) backend:
//! the module is taken through [`Module::valid`] and the image through `Tensor::inner`, so
//! BatchNorm uses, and never updates, its running statistics, no graph is recorded, and the
//! result is lifted back with `Tensor::from_inner` as a constant. Its parameters are also
//! frozen (`Module::freeze`), so they never appear in `GradientsParams`.
//!
//! # Switches
//! - [`FrozenMode::ReleasedTrainingBatchNorm`]: the released code leaves this branch's
//!   BatchNorm in training mode (batch statistics, running statistics updated every step)
//!   while computing no gradient. The branch then runs on the autodiff device on a detached
//!   image with gradient-free parameters, and its outputs are detached.
//! - [`FrozenMode::Trainable`]: Table V's "unfrozen backbone" ablation, an ordinary trainable
//!   ResNet-50 whose gradients flow through CAFFE.
//! - `strip_last_block_relus`: the released code sets `layerN[-1].relu = nn.Identity()`, which
//!   in torchvision's Bottleneck removes all three ReLUs of each stage's last block, takes the
//!   stage feature before any ReLU and applies `F.relu` before the next stage. With the switch
//!   on we do exactly that (on the blocks of `crate::resnet`); off (default), the torchvision
//!   ResNet is unchanged.

use crate::precision::conv2d;
use crate::sync_bn::batch_norm;
use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use crate::resnet::{ResidualBlock, ResnetEncoder, INPUT_MEAN, INPUT_STD};

use super::error::ScipadPoseError;

/// How the feature-flow backbone is run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum FrozenMode {
    /// Frozen, inference-mode BatchNorm, outside autodiff (the paper's design).
    #[default]
    Frozen,
    /// Frozen weights but BatchNorm in training mode, as the released code.
    ReleasedTrainingBatchNorm,
    /// Trainable backbone (Table V ablation "unfrozen backbone").
    Trainable,
}

/// The feature-flow backbone and how to run it.
#[derive(Module, Debug)]
pub struct FrozenFeatureBranch {
    /// torchvision ResNet-50 with layer1..layer3 only (layer4 is never used).
    pub encoder: ResnetEncoder,
    #[module(skip)]
    mode: FrozenMode,
    #[module(skip)]
    strip_last_block_relus: bool,
}

impl FrozenFeatureBranch {
    /// Wraps a ResNet encoder (3 input channels, at least 3 layers; layer4 is never run),
    /// freezing its parameters unless `mode` is [`FrozenMode::Trainable`].
    ///
    /// # Errors
    /// [`ScipadPoseError::BadConfig`] for an encoder with fewer than 3 layers or not 3 inputs.
    pub fn new(
        encoder: ResnetEncoder,
        mode: FrozenMode,
        strip_last_block_relus: bool,
    ) -> Result<Self, ScipadPoseError> {
        if encoder.num_layers() < 3 || encoder.in_channels != 3 {
            return Err(ScipadPoseError::BadConfig(format!(
                "the frozen feature branch needs a 3-channel ResNet with layer1..layer3, got {} \
                 input channels and {} layers",
                encoder.in_channels,
                encoder.num_layers()
            )));
        }
        let encoder = match mode {
            // No gradients and BatchNorm flags off: even a stray autodiff call stays frozen.
            FrozenMode::Frozen => encoder.freeze(),
            // No gradients, BatchNorm left in training mode (released behaviour).
            FrozenMode::ReleasedTrainingBatchNorm => encoder.no_grad(),
            FrozenMode::Trainable => encoder,
        };
        Ok(Self {
            encoder,
            mode,
            strip_last_block_relus,
        })
    }

    /// Loads torchvision ResNet-50 weights into the encoder
    /// ([`crate::pretrained::load_resnet_weights`]) and freezes it again as `mode` says
    /// (loading replaces the parameters, and with them their gradient flags).
    ///
    /// # Errors
    /// [`crate::pretrained::PretrainedError`] naming the file and tensor.
    pub fn with_resnet_weights(
        self,
        path: &std::path::Path,
    ) -> Result<(Self, crate::pretrained::LoadReport), crate::pretrained::PretrainedError> {
        let mut encoder = self.encoder;
        let report = crate::pretrained::load_resnet_weights(&mut encoder, path)?;
        let branch = Self::new(encoder, self.mode, self.strip_last_block_relus)
            .expect("loading keeps the encoder's layout");
        Ok((branch, report))
    }

    /// The mode this branch was built with.
    pub fn mode(&self) -> FrozenMode {
        self.mode
    }

    /// Features of one frame at H/4, H/8, H/16.
    ///
    /// # Shapes
    /// - `image`: `[B, 3, H, W]`, values in [0, 1] (normalised here as (x - 0.45) / 0.225)
    /// - output: `[B, 4w, H/4, W/4]`, `[B, 8w, H/8, W/8]`, `[B, 16w, H/16, W/16]`
    ///   (w = base width: 256 / 512 / 1024 channels at full size)
    ///
    /// # Errors
    /// An image the encoder rejects (channels, size).
    pub fn forward(&self, image: Tensor<4>) -> Result<[Tensor<4>; 3], ScipadPoseError> {
        self.encoder.check_input(image.dims())?;
        match self.mode {
            FrozenMode::Frozen => {
                // Lifted back with the caller's checkpointing strategy (mixing strategies in
                // one operation panics in burn).
                let strategy = image.gradient_checkpointing_strategy();
                let encoder = self.encoder.valid(); // inner backend, inference BatchNorm
                let features = self.run(&encoder, image.inner());
                Ok(features.map(|f| match strategy {
                    Some(s) => Tensor::from_inner(f).with_gradient_checkpointing_strategy(s),
                    None => f,
                }))
            }
            FrozenMode::ReleasedTrainingBatchNorm => {
                let features = self.run(&self.encoder, image.detach());
                Ok(features.map(|f| f.detach()))
            }
            FrozenMode::Trainable => Ok(self.run(&self.encoder, image)),
        }
    }

    fn run(&self, encoder: &ResnetEncoder, image: Tensor<4>) -> [Tensor<4>; 3] {
        let x = if encoder.normalize_input {
            image.sub_scalar(INPUT_MEAN).div_scalar(INPUT_STD)
        } else {
            image
        };
        let x = relu(batch_norm(&encoder.bn1, conv2d(&encoder.conv1, x))); // [B, w, H/2, W/2]
        let mut x = encoder.maxpool.forward(x); // [B, w, H/4, W/4]
        let layers: [&[ResidualBlock]; 3] = [
            &encoder.layer1,
            // Present: `new` checked that the encoder has at least three layers.
            encoder.layer2.as_deref().unwrap_or(&[]),
            encoder.layer3.as_deref().unwrap_or(&[]),
        ];
        let mut out = Vec::with_capacity(3);
        for layer in layers {
            let last = layer.len().saturating_sub(1);
            for (i, block) in layer.iter().enumerate() {
                x = if self.strip_last_block_relus && i == last {
                    block_without_relus(block, x)
                } else {
                    block.forward(x, true) // [B, c_k, H/2^(k+1), W/2^(k+1)]
                };
            }
            out.push(x.clone());
            if self.strip_last_block_relus {
                x = relu(x); // released: F.relu before the next stage
            }
        }
        let mut out = out.into_iter();
        [
            out.next().expect("three stages"),
            out.next().expect("three stages"),
            out.next().expect("three stages"),
        ]
    }
}

/// A residual block with every ReLU replaced by the identity (torchvision's block after
/// `block.relu = nn.Identity()`, as in the released frozen branch).
///
/// # Shapes
/// `[B, in, h, w]` -> `[B, out, h / stride, w / stride]`
fn block_without_relus(block: &ResidualBlock, x: Tensor<4>) -> Tensor<4> {
    let identity = match &block.downsample {
        Some((conv, bn)) => batch_norm(bn, conv2d(conv, x.clone())),
        None => x.clone(),
    };
    let out = batch_norm(&block.bn1, conv2d(&block.conv1, x));
    let out = batch_norm(&block.bn2, conv2d(&block.conv2, out));
    let out = match (&block.conv3, &block.bn3) {
        (Some(conv3), Some(bn3)) => batch_norm(bn3, conv2d(conv3, out)),
        _ => out,
    };
    out + identity
}
