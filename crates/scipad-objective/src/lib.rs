//! The self-supervised objective of Monodepth2 (the Monodepth2 row of SCIPaD's Table IV):
//! photometric reprojection error with SSIM, per-pixel minimum, auto-masking, and
//! edge-aware smoothness.

pub mod ssim;
pub mod photometric;
pub mod smoothness;
pub mod loss;
