//! KITTI evaluation metrics as the community's reference scripts compute them.
//!
//! - [`depth`]: Monodepth2's `compute_errors` (Abs Rel, Sq Rel, RMSE, RMSE log, δ < 1.25ⁿ),
//!   the depth-range mask and per-image median scaling.

pub mod depth;
