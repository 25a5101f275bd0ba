//! The camera rig: four rectified KITTI cameras and the Velodyne, and the text of the
//! calibration files that describe them.
//!
//! Conventions (as KITTI after rectification):
//! - All four cameras share one intrinsic matrix `K` and are parallel (`R_rect_00 = I`);
//!   camera `i` differs from camera 0 by a pure x translation `b_i` written into
//!   `P_rect_0i[0,3] = fx * b_i`, so a point `X` in camera-0 coordinates projects to
//!   `K (X + (b_i, 0, 0))`, and camera `i` sits at `x = -b_i` in camera 0.
//!   `b = [0, -0.54, +0.06, -0.48]`: image_02 is 6 cm left of camera 0, image_03 48 cm right
//!   (stereo baseline 0.54 m), like KITTI (0.062, -0.471).
//! - Pixel centres are at integer coordinates: pixel (col j, row i) is the ray through
//!   `(u, v) = (j, i)`, the convention of KITTI's calibration and of Monodepth2's warp.
//! - The Velodyne has x forward, y left, z up; `calib_velo_to_cam.txt` holds `R, T` with
//!   `p_cam0 = R p_velo + T`; here `R` is the exact axis permutation and `T = (0, -0.08,
//!   -0.27)`: the scanner is 0.27 m behind camera 0 and 8 cm higher (KITTI: -0.272, -0.076).
//! - Every number is rounded to the precision it is written with before it is used, so the
//!   rendered pixels and the written files agree exactly.

use crate::math::{fmt_e, round_e, Mat3, Pose, Vec3};

/// Camera x offsets `b_i` (metres) with `P_rect_0i[0,3] = fx * b_i`.
pub const CAMERA_OFFSETS: [f64; 4] = [0.0, -0.54, 0.06, -0.48];
/// KITTI's rectified intrinsics for 1242x375, kept as fractions of the image size.
const KITTI_FX: f64 = 721.5377;
const KITTI_CX: f64 = 609.5593;
const KITTI_CY: f64 = 172.854;
const KITTI_W: f64 = 1242.0;
const KITTI_H: f64 = 375.0;

/// Pinhole intrinsics of the rectified cameras, in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

#[derive(Clone, Debug)]
pub struct Rig {
    pub width: usize,
    pub height: usize,
    pub k: Intrinsics,
    /// `P_rect_0i[0,3]` as written (pixels times metres).
    pub p_tx: [f64; 4],
    /// Velodyne to camera 0: `p_cam0 = velo_r p_velo + velo_t`.
    pub velo_r: Mat3,
    pub velo_t: Vec3,
}

impl Rig {
    /// KITTI's intrinsics scaled to `width x height` (fx by width, fy by height).
    pub fn new(width: usize, height: usize) -> Rig {
        let sx = width as f64 / KITTI_W;
        let sy = height as f64 / KITTI_H;
        let k = Intrinsics {
            fx: round_e(KITTI_FX * sx, 6),
            fy: round_e(KITTI_FX * sy, 6),
            cx: round_e(KITTI_CX * sx, 6),
            cy: round_e(KITTI_CY * sy, 6),
        };
        let p_tx = CAMERA_OFFSETS.map(|b| round_e(k.fx * b, 6));
        Rig {
            width,
            height,
            k,
            p_tx,
            velo_r: Mat3([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]),
            velo_t: Vec3(0.0, -0.08, -0.27),
        }
    }

    /// Pose of camera `cam` in camera 0 (`T_c0_ci`), as the files imply: `-P[0,3]/fx`.
    pub fn camera_in_cam0(&self, cam: usize) -> Pose {
        Pose::translation(Vec3(-self.p_tx[cam] / self.k.fx, 0.0, 0.0))
    }

    /// Pose of the Velodyne in camera 0 (`T_c0_velo`), which is `[R | T]` itself.
    pub fn velo_in_cam0(&self) -> Pose {
        Pose {
            r: self.velo_r,
            t: self.velo_t,
        }
    }

    fn p_rect(&self, cam: usize) -> [f64; 12] {
        let k = &self.k;
        [
            k.fx,
            0.0,
            k.cx,
            self.p_tx[cam],
            0.0,
            k.fy,
            k.cy,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ]
    }

    fn k_row_major(&self) -> [f64; 9] {
        let k = &self.k;
        [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]
    }

    fn tr_velo_to_cam(&self) -> [f64; 12] {
        Pose {
            r: self.velo_r,
            t: self.velo_t,
        }
        .to_row_major_3x4()
    }

    /// `calib_cam_to_cam.txt` of KITTI Raw. The cameras are synthetic and undistorted, so
    /// the unrectified size `S_0i` equals the rectified one, `D_0i` is zero and `R_0i` is I.
    pub fn cam_to_cam_text(&self) -> String {
        let e = |v: &[f64]| v.iter().map(|x| fmt_e(*x, 6)).collect::<Vec<_>>().join(" ");
        let size = [self.width as f64, self.height as f64];
        let eye = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let mut s = String::new();
        s.push_str("calib_time: 01-Jan-2000 00:00:00\n");
        s.push_str(&format!("corner_dist: {}\n", fmt_e(0.0995, 6)));
        for cam in 0..4 {
            let t = [self.p_tx[cam] / self.k.fx, 0.0, 0.0];
            s.push_str(&format!("S_{cam:02}: {}\n", e(&size)));
            s.push_str(&format!("K_{cam:02}: {}\n", e(&self.k_row_major())));
            s.push_str(&format!("D_{cam:02}: {}\n", e(&[0.0; 5])));
            s.push_str(&format!("R_{cam:02}: {}\n", e(&eye)));
            // T_0i maps camera-0 points into camera i: +b_i.
            s.push_str(&format!("T_{cam:02}: {}\n", e(&t)));
            s.push_str(&format!("S_rect_{cam:02}: {}\n", e(&size)));
            s.push_str(&format!("R_rect_{cam:02}: {}\n", e(&eye)));
            s.push_str(&format!("P_rect_{cam:02}: {}\n", e(&self.p_rect(cam))));
        }
        s
    }

    /// `calib_velo_to_cam.txt` of KITTI Raw.
    pub fn velo_to_cam_text(&self) -> String {
        let e = |v: &[f64]| v.iter().map(|x| fmt_e(*x, 6)).collect::<Vec<_>>().join(" ");
        let r: Vec<f64> = self.velo_r.0.iter().flatten().copied().collect();
        let t = [self.velo_t.0, self.velo_t.1, self.velo_t.2];
        format!(
            "calib_time: 01-Jan-2000 00:00:00\nR: {}\nT: {}\ndelta_f: {}\ndelta_c: {}\n",
            e(&r),
            e(&t),
            e(&[0.0, 0.0]),
            e(&[0.0, 0.0])
        )
    }

    /// `sequences/%02d/calib.txt` of KITTI Odometry: P0..P3 and Tr (Velodyne to rectified
    /// camera 0), 12 digits like the real files.
    pub fn odometry_calib_text(&self) -> String {
        let e = |v: &[f64]| {
            v.iter()
                .map(|x| fmt_e(*x, 12))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let mut s = String::new();
        for cam in 0..4 {
            s.push_str(&format!("P{cam}: {}\n", e(&self.p_rect(cam))));
        }
        s.push_str(&format!("Tr: {}\n", e(&self.tr_velo_to_cam())));
        s
    }
}
