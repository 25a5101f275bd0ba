//! Edge-aware smoothness of disparity, as Monodepth2's `get_smooth_loss`: first differences
//! of the disparity, down-weighted by `exp(−|∇I|)` where the image has edges, so depth may
//! jump where colour does.
//!
//! Monodepth2 normalises the disparity by its per-image mean first ([`mean_normalise`]), so
//! the loss cannot be reduced by shrinking the disparity as a whole (the scale ambiguity of
//! monocular training would otherwise let it collapse).

use burn::prelude::*;

use crate::{expect_shape, ObjectiveError};

/// Monodepth2's guard in the mean normalisation.
pub const MEAN_NORMALISE_EPS: f64 = 1e-7;

/// `disp / (mean over H, W of disp + 1e-7)`, per image and channel.
///
/// # Shapes
/// - `disp`: `[B, 1, H, W]`
/// - returns `[B, 1, H, W]`
pub fn mean_normalise(disp: Tensor<4>) -> Tensor<4> {
    let mean = disp.clone().mean_dim(2).mean_dim(3); // [B, 1, 1, 1]
    disp / mean.add_scalar(MEAN_NORMALISE_EPS)
}

/// `mean(|∂x d| · exp(−mean_c |∂x I|)) + mean(|∂y d| · exp(−mean_c |∂y I|))`.
///
/// # Shapes
/// - `disp`: `[B, 1, H, W]` (already mean-normalised, as Monodepth2 calls it)
/// - `image`: `[B, C, H, W]` at the same resolution
/// - returns `[1]`
///
/// # Errors
/// [`ObjectiveError::Shape`] if the sizes differ, `disp` has more than one channel, or the
/// image is smaller than 2×2.
pub fn edge_aware_smoothness(
    disp: Tensor<4>,
    image: Tensor<4>,
) -> Result<Tensor<1>, ObjectiveError> {
    let [b, _, h, w] = image.dims();
    expect_shape("edge_aware_smoothness disp", &[b, 1, h, w], &disp.dims())?;
    if h < 2 || w < 2 {
        return Err(ObjectiveError::Shape {
            field: "edge_aware_smoothness image".into(),
            expected: "[B, C, H, W] with H, W >= 2".into(),
            got: image.dims().to_vec(),
        });
    }
    let dx = |t: Tensor<4>| {
        let [b, c, h, w] = t.dims();
        t.clone().slice([0..b, 0..c, 0..h, 0..w - 1]) - t.slice([0..b, 0..c, 0..h, 1..w])
        // [B, C, H, W-1]
    };
    let dy = |t: Tensor<4>| {
        let [b, c, h, w] = t.dims();
        t.clone().slice([0..b, 0..c, 0..h - 1, 0..w]) - t.slice([0..b, 0..c, 1..h, 0..w])
        // [B, C, H-1, W]
    };
    let grad_disp_x = dx(disp.clone()).abs();
    let grad_disp_y = dy(disp).abs();
    let grad_img_x = dx(image.clone()).abs().mean_dim(1); // [B, 1, H, W-1]
    let grad_img_y = dy(image).abs().mean_dim(1); // [B, 1, H-1, W]
    let x_term = (grad_disp_x * grad_img_x.neg().exp()).mean();
    let y_term = (grad_disp_y * grad_img_y.neg().exp()).mean();
    Ok(x_term + y_term)
}
