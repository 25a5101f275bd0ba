//! Differentiable camera geometry in burn: bilinear resizing with gradients on every
//! backend, back-projection, projection, poses, warping.
//!
//! Everything is generic over the backend through the run-time [`burn::prelude::Device`] of
//! the input tensors, and differentiable wherever the inputs are on an autodiff device.
//!
//! - [`resize`]: [`resize::resize_bilinear`], bilinear resize as two matrix products
//!   (burn's bilinear `interpolate` has no backward on the JIT backends); `align_corners`
//!   explicit.
//! - [`camera`]: [`camera::BackprojectDepth`], [`camera::Project3D`],
//!   [`camera::scale_intrinsics`] (Monodepth2's `layers.py`).
//! - [`pose`]: axis-angle + translation to 4×4 transforms (Monodepth2's `layers.py`).
//! - [`warp`]: grid-sampling a source image at projected coordinates, with the
//!   `align_corners` choice explained.

pub mod camera;
pub mod pose;
pub mod resize;
pub mod warp;
