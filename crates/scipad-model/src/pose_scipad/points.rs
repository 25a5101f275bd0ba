//! The point cloud clue of PCA (paper eq. 7): DepthNet's depth of frame 0 back-projected with
//! the inverse intrinsics, `P = z K^-1 [u, v, 1]^T`, then resized to each CAFFE level.
//!
//! # Conventions
//! - Back-projection is `scipad_geometry::camera::BackprojectDepth` (pixel centres at integer
//!   coordinates, `inv_k` for the resolution of `depth`).
//! - Resizing is `scipad_geometry::resize::resize_bilinear` with **align-corners true**, as the
//!   released `F.interpolate(point_cloud, size, mode="bilinear", align_corners=True)`; it
//!   carries gradients on every backend.
//! - The depth is detached by default, so no gradient flows from the PoseNet into the DepthNet
//!   through the point cloud; `detach = false` lets it flow.

use burn::tensor::Tensor;
use scipad_geometry::camera::BackprojectDepth;
use scipad_geometry::resize::resize_bilinear;

use super::error::ScipadPoseError;

/// Camera-frame points `(x, y, z)` of every pixel, resized to each of `sizes`.
///
/// # Shapes
/// - `depth`: `[B, 1, H, W]`; `inv_k`: `[B, 4, 4]` (top-left 3x3 used)
/// - output level `i`: `[B, 3, sizes[i][0], sizes[i][1]]`
///
/// # Errors
/// Depth or intrinsics of the wrong shape (named in the error).
pub fn point_cloud_pyramid(
    depth: Tensor<4>,
    inv_k: Tensor<3>,
    sizes: [[usize; 2]; 3],
    detach: bool,
) -> Result<[Tensor<4>; 3], ScipadPoseError> {
    let [b, c, h, w] = depth.dims();
    if c != 1 {
        return Err(ScipadPoseError::BadShape {
            name: "depth",
            shape: depth.dims().to_vec(),
            expected: "[B, 1, H, W]".into(),
        });
    }
    let depth = if detach { depth.detach() } else { depth };
    let points = BackprojectDepth::new(h, w).forward(depth, inv_k)?; // [B, 4, H*W]
    let points = points.slice([0..b, 0..3, 0..h * w]).reshape([b, 3, h, w]); // [B, 3, H, W]
    let [s0, s1, s2] = sizes;
    Ok([
        resize_bilinear(points.clone(), s0, true)?, // [B, 3, H/4, W/4], align-corners true
        resize_bilinear(points.clone(), s1, true)?, // [B, 3, H/8, W/8]
        resize_bilinear(points, s2, true)?,         // [B, 3, H/16, W/16]
    ])
}
