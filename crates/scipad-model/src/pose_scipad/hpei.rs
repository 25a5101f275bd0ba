//! HPEI, the hierarchical positional embedding injector (paper eq. 9).
//!
//! For the three levels `i = 1..3` (H/4, H/8, H/16) that have positional embeddings:
//!
//! ```text
//! fused_0 = 0
//! fused_i = down(ReLU(conv3x3_i(g_i * reduce_i(F_p,i) + (1 - g_i) * F_s,i + fused_{i-1})))
//! out     = F_s,4 + fused_3                                  (H/32)
//! ```
//!
//! `reduce_i` is a 1x1 convolution `E -> c_i`, `conv3x3_i` maps `c_i -> c_{i+1}` (padding 1),
//! and the gates `g_i` are learnable scalars initialised at 0 (so at initialisation the
//! network decodes the semantic features only, and the positional path opens as training
//! moves the gates), as released.
//!
//! `down` is the released code's `F.interpolate(scale_factor=0.5, mode="bilinear")` with
//! align-corners false. On even sizes every output pixel centre falls exactly between four
//! input pixels, so it equals 2x2 average pooling with stride 2; image sizes are multiples of
//! 32, so H/4..H/16 are always even and we use `AvgPool2d` (exact, and with a gradient on
//! every backend, unlike burn's bilinear `interpolate`).

use crate::precision::conv2d;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::nn::PaddingConfig2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// How positional and semantic features are combined (Table V's HPEI rows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum HpeiMode {
    /// Eq. 9 with learnable gates (the paper).
    #[default]
    Gated,
    /// Ablation "w/o gating mechanism": `reduce(F_p) + F_s + fused_{i-1}`, no gates.
    Ungated,
    /// Ablation "decode F_p only": `reduce(F_p) + fused_{i-1}`; the result is decoded without
    /// the semantic branch, which is then not built at all.
    PositionalOnly,
}

/// The injector. Built by [`Hpei::new`] from the semantic stage widths.
#[derive(Module, Debug)]
pub struct Hpei {
    /// Per-level channel reduction `E -> c_i` (1x1), levels H/4, H/8, H/16.
    pub reduce: Vec<Conv2d>,
    /// Per-level 3x3 convolutions `c_i -> c_{i+1}`.
    pub convs: Vec<Conv2d>,
    /// The three gates `g_i`, initialised at 0; `None` without gating.
    pub gates: Option<Param<Tensor<1>>>,
    /// x0.5 downsampling (equal to bilinear, align-corners false, on even sizes).
    pub down: AvgPool2d,
    #[module(skip)]
    mode: HpeiMode,
}

/// Number of levels with positional embeddings.
pub const HPEI_LEVELS: usize = 3;

impl Hpei {
    /// `semantic_channels`: widths `c_1..c_4` of the semantic stages (64, 128, 256, 512 for
    /// ResNet-18); `embed_dim`: the PCA embedding width.
    pub fn new(
        semantic_channels: [usize; 4],
        embed_dim: usize,
        mode: HpeiMode,
        device: &Device,
    ) -> Self {
        let reduce = (0..HPEI_LEVELS)
            .map(|i| Conv2dConfig::new([embed_dim, semantic_channels[i]], [1, 1]).init(device))
            .collect();
        let convs = (0..HPEI_LEVELS)
            .map(|i| {
                Conv2dConfig::new([semantic_channels[i], semantic_channels[i + 1]], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device)
            })
            .collect();
        let gates = (mode == HpeiMode::Gated)
            .then(|| Param::from_tensor(Tensor::zeros([HPEI_LEVELS], device)));
        Self {
            reduce,
            convs,
            gates,
            down: AvgPool2dConfig::new([2, 2]).init(),
            mode,
        }
    }

    /// The combination mode this injector was built with.
    pub fn mode(&self) -> HpeiMode {
        self.mode
    }

    /// Fuses the positional embeddings into the semantic features.
    ///
    /// `semantic` must be `Some` unless the mode is [`HpeiMode::PositionalOnly`], where it is
    /// ignored; the SCIPaD PoseNet guarantees this pairing.
    ///
    /// # Shapes
    /// - `semantic`: `[B, c_i, H/2^(i+1), W/2^(i+1)]` for `i = 1..4`
    /// - `positional`: `[B, E, H/2^(i+1), W/2^(i+1)]` for `i = 1..3`
    /// - output: `[B, c_4, H/32, W/32]`
    pub fn forward(
        &self,
        semantic: Option<[Tensor<4>; 4]>,
        positional: [Tensor<4>; 3],
    ) -> Tensor<4> {
        let semantic = semantic.filter(|_| self.mode != HpeiMode::PositionalOnly);
        let mut fused: Option<Tensor<4>> = None; // fused_{i-1}, [B, c_i, h_i, w_i]
        let mut semantic_levels = semantic.map(|s| s.into_iter());
        for (i, pos) in positional.into_iter().enumerate() {
            let pos = conv2d(&self.reduce[i], pos); // [B, c_i, h_i, w_i]
            let sem = semantic_levels.as_mut().and_then(|s| s.next());
            let mut x = match (&self.gates, sem) {
                (Some(g), Some(sem)) => {
                    let gate = g.val().slice(i..i + 1).reshape([1, 1, 1, 1]);
                    pos * gate.clone() + sem * (gate.neg().add_scalar(1.0))
                }
                (None, Some(sem)) => pos + sem,
                (_, None) => pos,
            };
            if let Some(prev) = fused.take() {
                x = x + prev;
            }
            let x = relu(conv2d(&self.convs[i], x)); // [B, c_{i+1}, h_i, w_i]
            fused = Some(self.down.forward(x)); // [B, c_{i+1}, h_i/2, w_i/2]
        }
        let deepest = semantic_levels.and_then(|mut s| s.next()); // F_s,4
        let fused = fused.expect("HPEI has three levels");
        match deepest {
            Some(f4) => f4 + fused, // [B, c_4, H/32, W/32]
            None => fused,
        }
    }
}
