//! TriDepth's semantic-aware triplet loss (Chen et al., WACV 2023, "Self-supervised Monocular
//! Depth Estimation: Solving the Edge-Fattening Problem"), on the depth decoder's features.
//!
//! As `compute_sgt_loss` / `compute_affinity` of xingyuuchen/tri-depth
//! `manydepth/trainer.py:687-741` (commit 4ae4085), which SCIPaD's release trains with
//! unchanged (fengyi233/SCIPaD `trainer.py:522-574`, commit 9d24467). For each scale `s` of
//! `scales`:
//! 1. The label map is resized to the scale by nearest neighbour (`F.interpolate`, for the
//!    exact factors used here: every `2^s`-th pixel) and padded by `k / 2` with −1; the
//!    decoder features are L2-normalised over channels (`F.normalize`, eps 1e-12) and padded
//!    with 0.
//! 2. In each pixel's `k × k` window, neighbours with the same label are positives and the
//!    others negatives (padding counts as a negative; the centre is a positive); the distance
//!    to a neighbour is `sqrt(max(2 − 2 cos, 1e-9))` (padded neighbours: √2).
//! 3. A pixel is a *boundary* anchor when it has at least `k − 1` positives and at least
//!    `k − 1` negatives. Since the −1 padding counts as negatives, pixels near the image
//!    border are anchors even inside one region, as released.
//! 4. Positive distance: the mean over the positives. Negative distance: the smallest over
//!    the negatives (hardest negative, released default) or their mean.
//! 5. Per anchor: `pos + max(0, margin − neg)` (the "isolated" triplet, released default) or
//!    `max(0, margin + pos − neg)`; the mean over the batch's anchors, divided by `2^s`.
//!
//! The sum over scales is returned; the framework objective multiplies it by `weight`.
//! Where a scale has no anchor at all the released mean would be NaN; it is 0 here.

use burn::prelude::*;
use burn::tensor::ops::PadMode;

use crate::{expect_shape, ObjectiveError};

/// Released values: TriDepth `options.py:21-33` and SCIPaD `utils/config/defaults.py:27-35`.
#[derive(Config, Debug, PartialEq)]
pub struct TripletLossConfig {
    /// Decoder scales the loss is applied at (`sgt_scales = [3, 2, 1]`).
    #[config(default = "vec![3, 2, 1]")]
    pub scales: Vec<usize>,
    /// Window size (`sgt_kernel_size = [5, 5, 5]`); odd.
    #[config(default = 5)]
    pub kernel_size: usize,
    /// Margin. SCIPaD's release: `sgt_isolated_margin = 0.35` (defaults.py:34, overriding
    /// the 0.65 of line 33 and of TriDepth's options.py:31); the plain triplet's
    /// `sgt_margin` is 0.35 in both.
    #[config(default = 0.35)]
    pub margin: f64,
    /// The "isolated" form `pos + max(0, margin − neg)` (`disable_isolated_triplet = False`).
    #[config(default = true)]
    pub isolated: bool,
    /// Hardest negative instead of the mean negative (`disable_hardest_neg = False`).
    #[config(default = true)]
    pub hardest_negative: bool,
    /// Weight of the loss in the objective (`sgt = 0.1`).
    #[config(default = 0.1)]
    pub weight: f64,
}

/// Distance floor inside the square root (`torch.clamp(2 - 2 * similarity, min=1e-9)`).
pub const AFFINITY_FLOOR: f64 = 1e-9;
/// Stand-in distance for non-negatives when taking the hardest negative (`= 1e3`).
pub const NOT_NEGATIVE: f64 = 1e3;
/// `F.normalize`'s eps.
pub const NORMALIZE_EPS: f64 = 1e-12;

/// The label map at `1 / factor` of its size, nearest neighbour: `labels[.., ::f, ::f]`.
///
/// # Shapes
/// - `labels`: `[B, 1, H, W]` with H, W multiples of `factor`; returns `[B, 1, H/f, W/f]`
pub fn downsample_labels(labels: Tensor<4>, factor: usize) -> Tensor<4> {
    let [b, c, h, w] = labels.dims();
    if factor == 1 {
        return labels;
    }
    let (hs, ws) = (h / factor, w / factor);
    labels
        .reshape([b * c * hs, factor, ws, factor])
        .slice([0..b * c * hs, 0..1, 0..ws, 0..1])
        .reshape([b, c, hs, ws])
}

impl TripletLossConfig {
    /// Checks the values.
    ///
    /// # Errors
    /// [`ObjectiveError::Invalid`] naming the key.
    pub fn validate(&self) -> Result<(), ObjectiveError> {
        let invalid = |key: &str, message: String| {
            Err(ObjectiveError::Invalid {
                field: format!("TripletLossConfig.{key}"),
                message,
            })
        };
        if self.kernel_size == 0 || self.kernel_size.is_multiple_of(2) {
            return invalid(
                "kernel_size",
                format!("must be odd, got {}", self.kernel_size),
            );
        }
        if self.scales.is_empty() {
            return invalid("scales", "must name at least one scale".into());
        }
        for (key, v) in [("margin", self.margin), ("weight", self.weight)] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(key, format!("must be finite and >= 0, got {v}"));
            }
        }
        Ok(())
    }

    /// The loss of one scale, before the `1 / 2^s` weight; see the module docs.
    ///
    /// # Shapes
    /// - `features`: `[B, C, h, w]`; `labels`: `[B, 1, h, w]` (class ids as floats); `[1]`
    fn scale_loss(&self, features: Tensor<4>, labels: Tensor<4>) -> Tensor<1> {
        let [_, _, h, w] = features.dims();
        let k = self.kernel_size;
        let p = k / 2;
        // Floored under the root: the same values, and no NaN gradient where a pixel's
        // features are all zero (sqrt's derivative at 0 times clamp's zero).
        let norm = features
            .clone()
            .powf_scalar(2.0)
            .sum_dim(1)
            .clamp_min(NORMALIZE_EPS * NORMALIZE_EPS)
            .sqrt();
        let f = features / norm; // [B, C, h, w]
        let f_pad = f.clone().pad([(p, p), (p, p)], PadMode::Constant(0.0));
        let labels = labels.detach();
        let l_pad = labels
            .clone()
            .pad([(p, p), (p, p)], PadMode::Constant(-1.0));
        let [b, c, _, _] = f.dims();
        let mut distances = Vec::with_capacity(k * k);
        let mut positives = Vec::with_capacity(k * k);
        for dy in 0..k {
            for dx in 0..k {
                let shifted = f_pad.clone().slice([0..b, 0..c, dy..dy + h, dx..dx + w]);
                let cos = (f.clone() * shifted).sum_dim(1); // [B, 1, h, w]
                distances.push(
                    cos.mul_scalar(-2.0)
                        .add_scalar(2.0)
                        .clamp_min(AFFINITY_FLOOR)
                        .sqrt(),
                );
                let neighbour = l_pad.clone().slice([0..b, 0..1, dy..dy + h, dx..dx + w]);
                positives.push((neighbour - labels.clone()).equal_elem(0.0).float());
            }
        }
        let distance = Tensor::cat(distances, 1); // [B, k², h, w]
        let positive = Tensor::cat(positives, 1); // [B, k², h, w]
        let negative = positive.clone().neg().add_scalar(1.0);
        let pos_num = positive.clone().sum_dim(1); // [B, 1, h, w]
        let neg_num = negative.clone().sum_dim(1);
        let threshold = (k - 1) as f64;
        let anchor = pos_num
            .clone()
            .greater_equal_elem(threshold)
            .float()
            .mul(neg_num.clone().greater_equal_elem(threshold).float())
            .detach(); // [B, 1, h, w]
                       // The centre is always a positive, so pos_num >= 1.
        let pos_dist = (positive * distance.clone()).sum_dim(1) / pos_num;
        let neg_weighted = negative * distance;
        let neg_dist = if self.hardest_negative {
            let zero = neg_weighted.clone().equal_elem(0.0);
            neg_weighted.mask_fill(zero, NOT_NEGATIVE).min_dim(1)
        } else {
            // Only anchors are kept, and they have negatives; the clamp keeps others finite.
            neg_weighted.sum_dim(1) / neg_num.clamp_min(1.0)
        };
        let per_pixel = if self.isolated {
            pos_dist + neg_dist.neg().add_scalar(self.margin).clamp_min(0.0)
        } else {
            (pos_dist - neg_dist).add_scalar(self.margin).clamp_min(0.0)
        };
        let count = anchor.clone().sum().clamp_min(1.0);
        (per_pixel * anchor).sum() / count
    }

    /// TriDepth's triplet loss summed over `scales`, each divided by `2^s` (not yet
    /// multiplied by `weight`).
    ///
    /// # Shapes
    /// - `features[s]`: `[B, C_s, H / 2^s, W / 2^s]` for every `s` in `scales` (the decoder's
    ///   features indexed by scale, e.g. `DecoderOutput::features`)
    /// - `labels`: `[B, 1, H, W]` class ids (any values; only equality matters), H and W
    ///   multiples of `2^s`
    /// - returns `[1]`
    ///
    /// # Errors
    /// [`ObjectiveError`] for a bad configuration, a missing scale or a shape that does not
    /// fit.
    pub fn compute(
        &self,
        features: &[Tensor<4>],
        labels: Tensor<4>,
    ) -> Result<Tensor<1>, ObjectiveError> {
        self.validate()?;
        let [b, c, h, w] = labels.dims();
        if c != 1 {
            return Err(ObjectiveError::Shape {
                field: "triplet labels".into(),
                expected: format!("[{b}, 1, H, W]"),
                got: labels.dims().to_vec(),
            });
        }
        let mut total: Option<Tensor<1>> = None;
        for &s in &self.scales {
            let factor = 1usize << s;
            let Some(feature) = features.get(s) else {
                return Err(ObjectiveError::Invalid {
                    field: "triplet features".into(),
                    message: format!("scale {s} requested, {} scales given", features.len()),
                });
            };
            if h % factor != 0 || w % factor != 0 {
                return Err(ObjectiveError::Invalid {
                    field: "triplet labels".into(),
                    message: format!("{h}x{w} is not a multiple of 2^{s}"),
                });
            }
            let [fb, fc, fh, fw] = feature.dims();
            expect_shape(
                format!("triplet features[{s}]"),
                &[b, fc, h / factor, w / factor],
                &[fb, fc, fh, fw],
            )?;
            let labels_s = downsample_labels(labels.clone(), factor);
            let loss = self
                .scale_loss(feature.clone(), labels_s)
                .div_scalar(factor as f64);
            total = Some(match total {
                Some(t) => t + loss,
                None => loss,
            });
        }
        Ok(total.expect("validate() requires at least one scale"))
    }
}
