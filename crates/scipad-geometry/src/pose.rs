//! Camera motion from the pose network's 6 numbers, as Monodepth2's `layers.py`
//! (`rot_from_axisangle`, `get_translation_matrix`, `transformation_from_parameters`).
//!
//! # Conventions
//! - Axis-angle: the direction of the 3-vector is the rotation axis, its length the angle in
//!   radians (right-handed). Monodepth2 adds `1e-7` to the angle before dividing, so a zero
//!   vector gives the identity without a NaN; so do we.
//! - Transforms are 4×4 and act on homogeneous column vectors: `p' = M · p`.
//! - Monodepth2 passes `[B, 1, 3]` tensors; here the inputs are `[B, 3]` (squeeze the
//!   middle axis first).
//!
//! # API note for callers
//! - `rot_from_axisangle(axisangle [B,3]) -> [B,4,4]`
//! - `translation_matrix(translation [B,3]) -> [B,4,4]`
//! - `transformation_from_parameters(axisangle [B,3], translation [B,3], invert) -> [B,4,4]`:
//!   `T · R`, or with `invert = true` the inverse `Rᵀ · T(−t)` (Monodepth2 inverts the
//!   transform when the source frame precedes the target).

use burn::prelude::*;

use crate::camera::small_matmul;

/// Monodepth2's guard against dividing by a zero angle.
pub const AXISANGLE_EPS: f64 = 1e-7;

/// The floor of the squared rotation angle (rad²) under its square root; far below any
/// angle the PoseNet produces (1e-15 rad).
const ANGLE_SQUARED_FLOOR: f64 = 1e-30;

/// Builds `[B, 4, 4]` matrices from 16 `[B, 1]` entries given in row-major order.
fn assemble(entries: Vec<Tensor<2>>) -> Tensor<3> {
    let [b, _] = entries[0].dims();
    Tensor::cat(entries, 1).reshape([b, 4, 4]) // [B, 16] -> [B, 4, 4]
}

/// Rotation matrices (Rodrigues' formula) from axis-angle vectors.
///
/// # Shapes
/// - `vec`: `[B, 3]`
/// - returns `[B, 4, 4]`, rotation in the top-left 3×3, `1` at `[3, 3]`, zeros elsewhere
pub fn rot_from_axisangle(vec: Tensor<2>) -> Tensor<3> {
    let [b, _] = vec.dims();
    // Floored under the root: a zero vector would give sqrt an infinite derivative (NaN
    // gradients); torch.norm's derivative there is 0, and so is clamp's below the floor.
    let angle = vec
        .clone()
        .powi_scalar(2)
        .sum_dim(1)
        .clamp_min(ANGLE_SQUARED_FLOOR)
        .sqrt(); // [B, 1]
    let axis = vec / angle.clone().add_scalar(AXISANGLE_EPS); // [B, 3]
    let ca = angle.clone().cos();
    let sa = angle.sin();
    let c = ca.clone().neg().add_scalar(1.0);

    let x = axis.clone().slice([0..b, 0..1]); // [B, 1]
    let y = axis.clone().slice([0..b, 1..2]);
    let z = axis.slice([0..b, 2..3]);

    let (xs, ys, zs) = (
        x.clone() * sa.clone(),
        y.clone() * sa.clone(),
        z.clone() * sa,
    );
    let (x_c, y_c, z_c) = (x.clone() * c.clone(), y.clone() * c.clone(), z.clone() * c);
    let xy_c = x.clone() * y_c.clone();
    let yz_c = y.clone() * z_c.clone();
    let zx_c = z.clone() * x_c.clone();

    let zero = ca.zeros_like();
    let one = ca.ones_like();
    assemble(vec![
        x * x_c + ca.clone(),
        xy_c.clone() - zs.clone(),
        zx_c.clone() + ys.clone(),
        zero.clone(),
        xy_c + zs,
        y * y_c + ca.clone(),
        yz_c.clone() - xs.clone(),
        zero.clone(),
        zx_c - ys,
        yz_c + xs,
        z * z_c + ca,
        zero.clone(),
        zero.clone(),
        zero.clone(),
        zero,
        one,
    ])
}

/// Pure translations.
///
/// # Shapes
/// - `translation`: `[B, 3]`
/// - returns `[B, 4, 4]`: identity with `translation` in the last column
pub fn translation_matrix(translation: Tensor<2>) -> Tensor<3> {
    let [b, _] = translation.dims();
    let col = |i: usize| translation.clone().slice([0..b, i..i + 1]); // [B, 1]
    let zero = col(0).zeros_like();
    let one = zero.ones_like();
    assemble(vec![
        one.clone(),
        zero.clone(),
        zero.clone(),
        col(0),
        zero.clone(),
        one.clone(),
        zero.clone(),
        col(1),
        zero.clone(),
        zero.clone(),
        one.clone(),
        col(2),
        zero.clone(),
        zero.clone(),
        zero,
        one,
    ])
}

/// The 4×4 transform from the pose network's axis-angle and translation outputs.
///
/// With `invert = false` returns `T(t) · R(axisangle)`; with `invert = true` its inverse,
/// `R(axisangle)ᵀ · T(−t)` (Monodepth2 uses this for source frames before the target).
///
/// # Shapes
/// - `axisangle`, `translation`: `[B, 3]`
/// - returns `[B, 4, 4]`
pub fn transformation_from_parameters(
    axisangle: Tensor<2>,
    translation: Tensor<2>,
    invert: bool,
) -> Tensor<3> {
    let r = rot_from_axisangle(axisangle);
    // Element-wise products, not a matmul: f32 on every backend (see `small_matmul`).
    if invert {
        let r_t = r.swap_dims(1, 2);
        let t = translation_matrix(translation.neg());
        small_matmul(r_t, t)
    } else {
        small_matmul(translation_matrix(translation), r)
    }
}
