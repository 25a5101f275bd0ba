//! KITTI evaluation metrics as the community's reference scripts compute them.
//!
//! - [`depth`]: Monodepth2's `compute_errors` (Abs Rel, Sq Rel, RMSE, RMSE log, δ < 1.25ⁿ),
//!   the depth-range mask and per-image median scaling.
//! - [`protocol`]: whole-split evaluation: Eigen (Garg crop), the improved ground truth
//!   (`eigen_benchmark`) and Make3D, with Monodepth2's table and JSON reports.
//! - [`resize`]: OpenCV's `cv2.resize` (`INTER_LINEAR`, `INTER_NEAREST`) on `float32`.
//! - [`npy`]: `.npy` / `.npz` I/O incl. `gt_depths.npz` (a pickled object array).
//! - [`make3d`]: Make3D Test134 pairs, MATLAB v5 `.mat` reading, the 2:1 crop.
//! - [`odometry`]: KITTI odometry (devkit segment errors e_t / e_r, kitti-odom-eval's
//!   none/scale/6-DoF/7-DoF alignment, ATE, RPE), Monodepth2's 5-frame snippet ATE, and
//!   KITTI pose files.
//! - [`render`]: magma disparity pictures, abs-rel error maps, PNG files, trajectory SVG.
//! - [`report`]: an evaluation as `report.html` + `report.md` with those pictures.

pub mod depth;
pub mod make3d;
pub mod npy;
pub mod odometry;
pub mod protocol;
pub mod render;
pub mod report;
pub mod resize;
