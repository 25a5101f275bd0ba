//! ManyDepth's losses between the multi-frame student and the single-frame teacher: the
//! consistency (motion) mask, the masks of the multi-frame reprojection and consistency
//! terms, the consistency loss, and the masked mean both reprojection terms use.
//!
//! Sources (read, not copied): nianticlabs/manydepth `manydepth/trainer.py` (commit a36212b)
//! and fengyi233/SCIPaD `trainer.py` (commit 9d24467), which is the same code.
//!
//! - The cost volume's confidence (H/4) and its matching depth are upsampled to full
//!   resolution by nearest neighbour (ManyDepth `trainer.py:368-373`).
//! - Motion masking (`compute_matching_mask`, `trainer.py:567-577`): the cost volume is not
//!   trusted where its matching depth and the teacher's depth differ by a factor of 2 or
//!   more, `(d_cv − d_mono) / d_mono < 1` and `(d_mono − d_cv) / d_cv < 1` must both hold;
//!   the trusted region is that mask times the confidence (`trainer.py:375-377`).
//! - The multi-frame reprojection loss is applied where the volume is trusted and the sample
//!   was not augmented (static-frame or zero-pose augmentation, `trainer.py:638-646`), with no
//!   auto-masking; everywhere else the consistency loss pulls the student's depth towards
//!   the teacher's (detached) depth: `mean(|d_multi − d_mono| · (1 − mask))` over all pixels
//!   (`trainer.py:654-659`).
//! - Both reprojection terms are averaged over their mask, `Σ(e · m) / (Σ m + 1e-7)`
//!   (`trainer.py:649-650`).

use burn::prelude::*;

use crate::{expect_shape, ObjectiveError};

/// Added to the mask's sum in [`masked_mean`] (ManyDepth `trainer.py:650`).
pub const MASKED_MEAN_EPS: f64 = 1e-7;
/// Ratio threshold of the motion mask (ManyDepth `trainer.py:575-576`).
pub const MATCHING_RATIO_LIMIT: f64 = 1.0;

/// Nearest-neighbour upsampling by an integer factor, each value copied into a
/// `factor × factor` block (PyTorch's `F.interpolate(mode="nearest")` to an exact multiple).
///
/// # Shapes
/// - `x`: `[B, C, h, w]`; returns `[B, C, h·f, w·f]`
pub fn upsample_nearest(x: Tensor<4>, factor: usize) -> Tensor<4> {
    if factor == 1 {
        return x;
    }
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, factor, w, factor])
        .reshape([b, c, h * factor, w * factor])
}

/// `Σ(values · mask) / (Σ mask + 1e-7)`.
///
/// # Shapes
/// - `values`, `mask`: the same shape; returns `[1]`
pub fn masked_mean(values: Tensor<4>, mask: Tensor<4>) -> Tensor<1> {
    (values * mask.clone()).sum() / mask.sum().add_scalar(MASKED_MEAN_EPS)
}

/// ManyDepth's motion mask: 1 where the cost volume's depth and the teacher's agree within
/// a factor of 2 (see the module docs); detached.
///
/// # Shapes
/// - `matching_depth`, `mono_depth`: `[B, 1, H, W]`; returns `[B, 1, H, W]` of 0/1
pub fn matching_mask(matching_depth: Tensor<4>, mono_depth: Tensor<4>) -> Tensor<4> {
    let (m, d) = (matching_depth.detach(), mono_depth.detach());
    let a = (m.clone() - d.clone()) / d.clone();
    let b = (d - m.clone()) / m;
    a.lower_elem(MATCHING_RATIO_LIMIT)
        .float()
        .mul(b.lower_elem(MATCHING_RATIO_LIMIT).float())
}

/// Switches of the multi-frame masks (ManyDepth's `--disable_motion_masking`,
/// `--no_matching_augmentation`; both off as released, so both parts are on here).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MultiFrameMaskOptions {
    /// Multiply the cost volume's confidence by [`matching_mask`], and apply the multi-frame
    /// reprojection only where the volume is trusted.
    pub motion_masking: bool,
    /// Leave augmented samples (static frame, zero pose) to the consistency loss alone.
    pub matching_augmentation: bool,
}

impl Default for MultiFrameMaskOptions {
    fn default() -> Self {
        Self {
            motion_masking: true,
            matching_augmentation: true,
        }
    }
}

/// Where each multi-frame term applies, at full resolution, detached.
#[derive(Debug, Clone)]
pub struct MultiFrameMasks {
    /// The trusted cost volume: confidence × motion mask (ManyDepth's
    /// `outputs["consistency_mask"]`), `[B, 1, H, W]`.
    pub trusted: Tensor<4>,
    /// Where the multi-frame reprojection loss applies, `[B, 1, H, W]`.
    pub reprojection: Tensor<4>,
    /// `1 − reprojection`: where the consistency loss applies, `[B, 1, H, W]`.
    pub consistency: Tensor<4>,
}

/// The masks of the multi-frame terms from the cost volume's outputs and the teacher.
///
/// # Shapes
/// - `confidence`, `matching_depth`: `[B, 1, h, w]` (the cost volume's, at H/4)
/// - `mono_depth`: `[B, 1, H, W]`, the teacher's scale-0 depth; `H = f·h`, `W = f·w`
/// - `augmented`: `B` flags, true for a sample given the static-frame or zero-pose
///   augmentation
///
/// # Errors
/// [`ObjectiveError`] when the shapes do not fit or `augmented` has the wrong length.
pub fn multi_frame_masks(
    confidence: Tensor<4>,
    matching_depth: Tensor<4>,
    mono_depth: Tensor<4>,
    augmented: &[bool],
    options: MultiFrameMaskOptions,
) -> Result<MultiFrameMasks, ObjectiveError> {
    let [b, _, h, w] = confidence.dims();
    let [_, _, full_h, full_w] = mono_depth.dims();
    expect_shape(
        "multi_frame_masks mono_depth",
        &[b, 1, full_h, full_w],
        &mono_depth.dims(),
    )?;
    expect_shape(
        "multi_frame_masks confidence",
        &[b, 1, h, w],
        &confidence.dims(),
    )?;
    expect_shape(
        "multi_frame_masks matching_depth",
        &[b, 1, h, w],
        &matching_depth.dims(),
    )?;
    if h == 0 || full_h % h != 0 || full_w % w != 0 || full_h / h != full_w / w {
        return Err(ObjectiveError::Invalid {
            field: "multi_frame_masks confidence".into(),
            message: format!("{h}x{w} does not divide the full resolution {full_h}x{full_w}"),
        });
    }
    if augmented.len() != b {
        return Err(ObjectiveError::Invalid {
            field: "multi_frame_masks augmented".into(),
            message: format!("one flag per sample: batch {b}, {} flags", augmented.len()),
        });
    }
    let factor = full_h / h;
    let device = confidence.device();
    let confidence = upsample_nearest(confidence.detach(), factor);
    let mut trusted = confidence;
    let mut reprojection = Tensor::<4>::ones([b, 1, full_h, full_w], &device);
    if options.motion_masking {
        let matching = upsample_nearest(matching_depth.detach(), factor);
        trusted = trusted * matching_mask(matching, mono_depth);
        reprojection = reprojection * trusted.clone();
    }
    if options.matching_augmentation {
        let keep: Vec<f32> = augmented
            .iter()
            .map(|&a| if a { 0.0 } else { 1.0 })
            .collect();
        let keep = Tensor::<4>::from_data(TensorData::new(keep, [b, 1, 1, 1]), &device);
        reprojection = reprojection * keep;
    }
    let consistency = reprojection.clone().neg().add_scalar(1.0);
    Ok(MultiFrameMasks {
        trusted,
        reprojection,
        consistency,
    })
}

/// ManyDepth's consistency loss: `mean(|multi_depth − mono_depth| · mask)` over all pixels,
/// with no gradient into the teacher.
///
/// # Shapes
/// - `multi_depth`, `mono_depth`, `mask`: `[B, 1, H, W]`; returns `[1]`
///
/// # Errors
/// [`ObjectiveError::Shape`] when the shapes differ.
pub fn consistency_loss(
    multi_depth: Tensor<4>,
    mono_depth: Tensor<4>,
    mask: Tensor<4>,
) -> Result<Tensor<1>, ObjectiveError> {
    expect_shape(
        "consistency_loss mono_depth",
        &multi_depth.dims(),
        &mono_depth.dims(),
    )?;
    expect_shape("consistency_loss mask", &multi_depth.dims(), &mask.dims())?;
    Ok(((multi_depth - mono_depth.detach()).abs() * mask.detach()).mean())
}

/// The auto-mask as ManyDepth (and TriDepth, SCIPaD) compute it for the single-frame
/// network: 1 where the warped error is at most the (noisy) identity error, i.e. where
/// `argmin([warped, identity]) == 0` (`compute_loss_masks`, `trainer.py:551-565`); detached.
/// Unlike Monodepth2 the identity error does not enter the optimised minimum: the warped
/// minimum is averaged over this mask ([`masked_mean`]).
///
/// # Shapes
/// - `warped_min`, `identity_min`: `[B, 1, H, W]`; returns `[B, 1, H, W]` of 0/1
pub fn automask(warped_min: Tensor<4>, identity_min: Tensor<4>) -> Tensor<4> {
    warped_min
        .detach()
        .lower_equal(identity_min.detach())
        .float()
}
