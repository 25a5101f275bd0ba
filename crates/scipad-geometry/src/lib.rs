//! Differentiable camera geometry in burn: bilinear resizing with gradients on every
//! backend, back-projection, projection, poses, warping.

pub mod resize;
pub mod camera;
pub mod pose;
pub mod warp;
