//! Photometric reprojection error, per-pixel minimum over source frames, and auto-masking, as
//! Monodepth2's `compute_reprojection_loss` and `compute_losses`.
//!
//! - Reprojection error per pixel: `ssim_weight · mean_c(SSIM-term) + l1_weight ·
//!   mean_c(|target − pred|)` (Monodepth2: 0.85 and 0.15).
//! - Per-pixel minimum over the source frames: a pixel occluded in one source is usually
//!   visible in the other.
//! - Auto-masking: the error of the *un-warped* sources (identity reprojection) competes in the
//!   same minimum. Where a static camera, an object moving with the camera, or a textureless
//!   region makes the un-warped source at least as good as the warp, the minimum picks the
//!   identity term, whose gradient reaches neither depth nor pose, so the pixel is effectively
//!   masked. Tiny Gaussian noise (`1e-5 · randn`) on the identity errors breaks exact ties.

use burn::prelude::*;
use burn::tensor::Distribution;

use crate::ssim::ssim_loss;
use crate::{expect_shape, ObjectiveError};

/// Weights of the two photometric terms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotometricWeights {
    /// Weight of the SSIM dissimilarity (Monodepth2: 0.85); 0 skips SSIM.
    pub ssim: f64,
    /// Weight of the L1 difference (Monodepth2: 0.15).
    pub l1: f64,
}

impl Default for PhotometricWeights {
    fn default() -> Self {
        Self {
            ssim: 0.85,
            l1: 0.15,
        }
    }
}

/// Reprojection error of `pred` against `target`, averaged over channels.
///
/// # Shapes
/// - `pred`, `target`: `[B, C, H, W]`
/// - returns `[B, 1, H, W]`
///
/// # Errors
/// [`ObjectiveError::Shape`] if the shapes differ or are smaller than 2×2 (with SSIM).
pub fn reprojection_error(
    pred: Tensor<4>,
    target: Tensor<4>,
    weights: PhotometricWeights,
) -> Result<Tensor<4>, ObjectiveError> {
    expect_shape("reprojection_error target", &pred.dims(), &target.dims())?;
    let l1 = (target.clone() - pred.clone()).abs().mean_dim(1); // [B, 1, H, W]
    if weights.ssim == 0.0 {
        return Ok(l1.mul_scalar(weights.l1));
    }
    let ssim = ssim_loss(pred, target)?.mean_dim(1); // [B, 1, H, W]
    Ok(ssim.mul_scalar(weights.ssim) + l1.mul_scalar(weights.l1))
}

/// How the per-pixel minimum is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinReprojectionOptions {
    /// Let the identity reprojection compete in the minimum (Monodepth2's auto-masking).
    pub automask: bool,
    /// Standard deviation of the tie-breaking noise added to the identity errors (1e-5).
    pub noise_std: f64,
    /// Average the errors over the sources before the minimum instead of taking it per
    /// source (Monodepth2's `--avg_reprojection`, off by default).
    pub average_sources: bool,
}

impl Default for MinReprojectionOptions {
    fn default() -> Self {
        Self {
            automask: true,
            noise_std: 1e-5,
            average_sources: false,
        }
    }
}

/// The per-pixel minimum and how often auto-masking won.
#[derive(Debug, Clone)]
pub struct MinReprojection {
    /// The per-pixel minimum error, `[B, 1, H, W]`: what is optimised.
    pub error: Tensor<4>,
    /// Per pixel 1.0 where an identity (un-warped) error won, i.e. the pixel is masked,
    /// else 0.0; `[B, 1, H, W]`, detached. All zeros without auto-masking.
    pub identity_selected: Tensor<4>,
}

/// Per-pixel minimum over the warped errors (and, with auto-masking, the identity errors).
///
/// # Shapes
/// - `warped_errors`, `identity_errors`: one `[B, 1, H, W]` per source frame
///   (`identity_errors` may be empty when auto-masking is off)
/// - returns `[B, 1, H, W]` tensors (see [`MinReprojection`])
///
/// # Errors
/// [`ObjectiveError::Invalid`] when there are no warped errors, or auto-masking is on and the
/// identity errors do not come one per source; [`ObjectiveError::Shape`] on mismatched shapes.
pub fn min_reprojection(
    warped_errors: Vec<Tensor<4>>,
    identity_errors: Vec<Tensor<4>>,
    options: MinReprojectionOptions,
) -> Result<MinReprojection, ObjectiveError> {
    let Some(first) = warped_errors.first() else {
        return Err(ObjectiveError::Invalid {
            field: "min_reprojection warped_errors".into(),
            message: "at least one source frame is needed".into(),
        });
    };
    let dims = first.dims();
    expect_shape(
        "min_reprojection warped_errors[0]",
        &[dims[0], 1, dims[2], dims[3]],
        &dims,
    )?;
    for (i, e) in warped_errors.iter().enumerate() {
        expect_shape(
            format!("min_reprojection warped_errors[{i}]"),
            &dims,
            &e.dims(),
        )?;
    }
    if options.automask && identity_errors.len() != warped_errors.len() {
        return Err(ObjectiveError::Invalid {
            field: "min_reprojection identity_errors".into(),
            message: format!(
                "auto-masking needs one identity error per source: {} warped, {} identity",
                warped_errors.len(),
                identity_errors.len()
            ),
        });
    }
    let device = first.device();

    let reduce = |errors: Vec<Tensor<4>>| {
        let all = Tensor::cat(errors, 1); // [B, S, H, W]
        if options.average_sources {
            all.mean_dim(1) // [B, 1, H, W]
        } else {
            all
        }
    };
    let warped = reduce(warped_errors);
    if !options.automask {
        let error = warped.min_dim(1); // [B, 1, H, W]
        let identity_selected = error.zeros_like().detach();
        return Ok(MinReprojection {
            error,
            identity_selected,
        });
    }

    for (i, e) in identity_errors.iter().enumerate() {
        expect_shape(
            format!("min_reprojection identity_errors[{i}]"),
            &dims,
            &e.dims(),
        )?;
    }
    let identity = reduce(identity_errors);
    let n_identity = identity.dims()[1];
    let noise = Tensor::<4>::random(identity.shape(), Distribution::Normal(0.0, 1.0), &device)
        .mul_scalar(options.noise_std);
    let combined = Tensor::cat(vec![identity + noise, warped], 1); // [B, S_id + S, H, W]
    let chosen = combined.clone().detach().argmin(1); // [B, 1, H, W], Int
    let identity_selected = chosen.lower_elem(n_identity as i64).float().detach();
    Ok(MinReprojection {
        error: combined.min_dim(1), // [B, 1, H, W]
        identity_selected,
    })
}
