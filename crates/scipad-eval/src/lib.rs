//! KITTI evaluation metrics as the community's reference scripts compute them.
//!
//! - [`depth`]: Monodepth2's `compute_errors` (Abs Rel, Sq Rel, RMSE, RMSE log, δ < 1.25ⁿ),
//!   the depth-range mask and per-image median scaling.
//! - [`odometry`]: KITTI odometry (devkit segment errors e_t / e_r, kitti-odom-eval's
//!   none/scale/6-DoF/7-DoF alignment, ATE, RPE), Monodepth2's 5-frame snippet ATE, and
//!   KITTI pose files.

pub mod depth;
pub mod odometry;
