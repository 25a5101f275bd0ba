//! Per-pixel structural dissimilarity, as Monodepth2's `SSIM` layer: local statistics from
//! 3×3 average pooling (stride 1) over reflection-padded images, `C1 = 0.01²`,
//! `C2 = 0.03²`, and the loss `clamp((1 − SSIM) / 2, 0, 1)`.
//!
//! Images are expected in `[0, 1]` (the constants assume a dynamic range of 1).

use burn::prelude::*;
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::{AvgPoolOptions, PadMode};

use crate::{expect_shape, ObjectiveError};

/// `C1 = (0.01 · L)²` with dynamic range `L = 1`.
pub const SSIM_C1: f64 = 0.01 * 0.01;
/// `C2 = (0.03 · L)²` with dynamic range `L = 1`.
pub const SSIM_C2: f64 = 0.03 * 0.03;

/// 3×3 mean with stride 1 over an image already padded by one pixel on each side.
fn local_mean(x: Tensor<4>) -> Tensor<4> {
    avg_pool2d(x, AvgPoolOptions::new([3, 3]).with_stride([1, 1])) // [B, C, H+2, W+2] -> [B, C, H, W]
}

/// The SSIM dissimilarity `clamp((1 − SSIM(x, y)) / 2, 0, 1)` per pixel and channel; 0 where
/// the images agree.
///
/// # Shapes
/// - `x`, `y`: `[B, C, H, W]` with `H, W ≥ 2` (reflection padding needs a neighbour)
/// - returns `[B, C, H, W]`
///
/// # Errors
/// [`ObjectiveError::Shape`] if the shapes differ or an image is smaller than 2×2.
pub fn ssim_loss(x: Tensor<4>, y: Tensor<4>) -> Result<Tensor<4>, ObjectiveError> {
    let dims = x.dims();
    expect_shape("ssim_loss y", &dims, &y.dims())?;
    if dims[2] < 2 || dims[3] < 2 {
        return Err(ObjectiveError::Shape {
            field: "ssim_loss x".into(),
            expected: "[B, C, H, W] with H, W >= 2".into(),
            got: dims.to_vec(),
        });
    }
    let x = x.pad((1, 1, 1, 1), PadMode::Reflect); // [B, C, H+2, W+2]
    let y = y.pad((1, 1, 1, 1), PadMode::Reflect);

    let mu_x = local_mean(x.clone()); // [B, C, H, W]
    let mu_y = local_mean(y.clone());
    let sigma_x = local_mean(x.clone().powi_scalar(2)) - mu_x.clone().powi_scalar(2);
    let sigma_y = local_mean(y.clone().powi_scalar(2)) - mu_y.clone().powi_scalar(2);
    let sigma_xy = local_mean(x * y) - mu_x.clone() * mu_y.clone();

    let numerator = (mu_x.clone() * mu_y.clone())
        .mul_scalar(2.0)
        .add_scalar(SSIM_C1)
        * sigma_xy.mul_scalar(2.0).add_scalar(SSIM_C2);
    let denominator = (mu_x.powi_scalar(2) + mu_y.powi_scalar(2)).add_scalar(SSIM_C1)
        * (sigma_x + sigma_y).add_scalar(SSIM_C2);
    Ok((numerator / denominator)
        .neg()
        .add_scalar(1.0)
        .div_scalar(2.0)
        .clamp(0.0, 1.0))
}
