//! Velodyne scans (`velodyne_points/data/%010d.bin`) and their projection to a sparse
//! ground-truth depth map, exactly as Monodepth2's `kitti_utils.generate_depth_map` does it
//! (the ground truth every KITTI Eigen-split number in the literature is computed against).
//!
//! A scan is a flat array of little-endian float32 `x, y, z, reflectance` records (16 bytes
//! each); `x` points forward, `y` left, `z` up, in metres.
//!
//! What Monodepth2 does, step by step, and so what [`project_to_depth_map`] does:
//! 1. `P_velo2im = (P_rect_0c · R_rect_00(4x4)) · velo2cam(4x4)`, in float64 (3x4).
//! 2. image size `(h, w)` = `S_rect_02` reversed, cast to int (truncation), for every camera.
//! 3. keep the points with Velodyne `x >= 0` (compared in float32), set the 4th coordinate
//!    (reflectance) to 1, and project in float64: `(u', v', z) = P_velo2im · (x, y, z, 1)`.
//! 4. `u = u'/z`, `v = v'/z`; pixel column `round(u) - 1`, row `round(v) - 1`, where `round`
//!    is NumPy's, i.e. half to even (the `- 1` mimics KITTI's 1-based MATLAB code).
//! 5. keep `0 <= col < w`, `0 <= row < h` (a NaN or infinite coordinate fails these tests).
//! 6. the stored depth is `z` (the projected camera depth, not the Velodyne `x`).
//! 7. `depth[rows, cols] = z` in point order (a later point overwrites an earlier one), then
//!    for every "duplicate" index the pixel of the *first* point of the group gets the
//!    minimum `z` of the group; duplicates are found with Monodepth2's
//!    `sub2ind = row * (w - 1) + col - 1`, which is not one-to-one: pixel `(r, w-1)` and
//!    pixel `(r+1, 0)` share an index. We reproduce that quirk so the maps are identical.
//! 8. negative depths are set to 0. 0 means "no measurement".
//!
//! The map is returned as f32, which is what Monodepth2's `export_gt_depth.py` stores
//! (`gt_depth.astype(np.float32)`); every step before that cast is done in f64 as they do.

use std::collections::HashMap;
use std::path::Path;

use crate::calib::{matmul, CamToCam, Mat34, Mat4, VeloToCam, IDENTITY4};
use crate::error::{DataError, Result};

/// A dense depth image, row-major: `data[row * width + col]`, metres, 0 = no measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl DepthMap {
    /// An all-invalid (zero) map.
    pub fn zeros(width: usize, height: usize) -> Self {
        DepthMap {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Depth at column `x`, row `y` (panics when out of range, like slice indexing).
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Number of pixels with a measurement (> 0).
    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|&&d| d > 0.0).count()
    }
}

/// Parses the bytes of a scan (`path` is used in errors only).
/// The size must be a multiple of 16 bytes (4 little-endian f32 per point).
pub fn parse_velodyne(path: impl AsRef<Path>, bytes: &[u8]) -> Result<Vec<[f32; 4]>> {
    if !bytes.len().is_multiple_of(16) {
        return Err(DataError::format(
            path.as_ref(),
            format!("Velodyne scan size {} bytes is not a multiple of 16 (x, y, z, reflectance as float32)", bytes.len()),
        ));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f =
                |i: usize| f32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]]);
            [f(0), f(1), f(2), f(3)]
        })
        .collect())
}

/// Reads a `.bin` scan from disk.
pub fn read_velodyne(path: impl AsRef<Path>) -> Result<Vec<[f32; 4]>> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    parse_velodyne(path, &bytes)
}

/// The bytes of a scan in KITTI's format.
pub fn encode_velodyne(points: &[[f32; 4]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Writes a `.bin` scan.
pub fn write_velodyne(path: impl AsRef<Path>, points: &[[f32; 4]]) -> Result<()> {
    let path = path.as_ref();
    std::fs::write(path, encode_velodyne(points)).map_err(|e| DataError::io(path, e))
}

/// `P_velo2im = (P_rect_0cam · R_rect_00(4x4)) · velo2cam(4x4)`, multiplied in that order.
pub fn velo_to_image(cam2cam: &CamToCam, velo2cam: &VeloToCam, cam: usize) -> Mat34 {
    let mut r_cam2rect: Mat4 = IDENTITY4;
    for r in 0..3 {
        r_cam2rect[r][..3].copy_from_slice(&cam2cam.r_rect_00[r]);
    }
    let p_rect = &cam2cam.cameras[cam].p_rect;
    matmul(&matmul(p_rect, &r_cam2rect), &velo2cam.to_mat4())
}

/// Projects a scan to a depth map of camera `cam` (0..=3; 2 = image_02), as Monodepth2's
/// `generate_depth_map(calib_dir, velo_filename, cam)` (see the module doc for each step):
/// the depth is the projected camera-frame z (`vel_depth=False`, what its training-time
/// depth metrics use). Fails only for a `cam` out of range or an `S_rect_02` that is not a
/// positive size.
pub fn project_to_depth_map(
    cam2cam: &CamToCam,
    velo2cam: &VeloToCam,
    points: &[[f32; 4]],
    cam: usize,
) -> Result<DepthMap> {
    project_to_depth_map_with(cam2cam, velo2cam, points, cam, false)
}

/// As [`project_to_depth_map`]; `vel_depth = true` stores each point's Velodyne forward
/// distance `x` instead of its camera z, as `generate_depth_map(.., vel_depth=True)` does.
/// Monodepth2's `export_gt_depth.py` (the Eigen benchmark's `gt_depths.npz`) uses `true`.
/// The nearest-point rule still compares camera z, as Monodepth2 compares the stored value:
/// with `vel_depth` it is the Velodyne `x` that is minimised.
#[allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x >= 0.0)` is deliberately true for NaN
pub fn project_to_depth_map_with(
    cam2cam: &CamToCam,
    velo2cam: &VeloToCam,
    points: &[[f32; 4]],
    cam: usize,
    vel_depth: bool,
) -> Result<DepthMap> {
    if cam > 3 {
        return Err(DataError::Invalid(format!(
            "camera {cam} out of range 0..=3"
        )));
    }
    // im_shape = S_rect_02[::-1].astype(np.int32): (height, width), truncated.
    let [sw, sh] = cam2cam.cameras[2].s_rect;
    // Bounded so that a corrupt calibration cannot ask for a huge allocation.
    if !(sw >= 1.0 && sh >= 1.0 && sw < 65536.0 && sh < 65536.0 && sw * sh < (1u64 << 28) as f64) {
        return Err(DataError::Invalid(format!(
            "S_rect_02 = {sw} {sh} is not an image size"
        )));
    }
    let (w, h) = (sw as i64, sh as i64);
    let p = velo_to_image(cam2cam, velo2cam, cam);

    // Projected, in-bounds points in scan order: (row, col, z).
    let mut kept: Vec<(i64, i64, f64)> = Vec::new();
    for pt in points {
        if !(pt[0] >= 0.0) {
            continue; // velo[velo[:, 0] >= 0, :] (float32 comparison; NaN dropped)
        }
        let x = [pt[0] as f64, pt[1] as f64, pt[2] as f64, 1.0];
        let dot = |row: &[f64; 4]| row[0] * x[0] + row[1] * x[1] + row[2] * x[2] + row[3] * x[3];
        let z = dot(&p[2]);
        let u = dot(&p[0]) / z;
        let v = dot(&p[1]) / z;
        let col = u.round_ties_even() - 1.0;
        let row = v.round_ties_even() - 1.0;
        if col >= 0.0 && row >= 0.0 && col < w as f64 && row < h as f64 {
            let value = if vel_depth { x[0] } else { z };
            kept.push((row as i64, col as i64, value));
        }
    }

    // depth[rows, cols] = z: the last write wins.
    let mut depth = vec![0.0f64; (w * h) as usize];
    for &(r, c, z) in &kept {
        depth[(r * w + c) as usize] = z;
    }

    // Monodepth2's duplicate handling over its (non-injective) sub2ind index.
    // group index -> (pixel of the first point, count, min z)
    let mut groups: HashMap<i64, (usize, usize, f64)> = HashMap::new();
    for &(r, c, z) in &kept {
        let ind = r * (w - 1) + c - 1;
        groups
            .entry(ind)
            .and_modify(|g| {
                g.1 += 1;
                if z < g.2 {
                    g.2 = z;
                }
            })
            .or_insert(((r * w + c) as usize, 1, z));
    }
    for (pixel, count, min_z) in groups.into_values() {
        if count > 1 {
            depth[pixel] = min_z;
        }
    }

    let data = depth
        .into_iter()
        .map(|d| if d < 0.0 { 0.0 } else { d as f32 })
        .collect();
    Ok(DepthMap {
        width: w as usize,
        height: h as usize,
        data,
    })
}

/// Monodepth2's `generate_depth_map(calib_dir, velo_filename, cam)`: reads
/// `calib_dir/calib_cam_to_cam.txt`, `calib_dir/calib_velo_to_cam.txt` and the scan, and
/// projects it (see [`project_to_depth_map`]).
pub fn generate_depth_map(
    calib_dir: impl AsRef<Path>,
    velo_path: impl AsRef<Path>,
    cam: usize,
) -> Result<DepthMap> {
    generate_depth_map_with(calib_dir, velo_path, cam, false)
}

/// `generate_depth_map(calib_dir, velo_filename, cam, vel_depth)` (see
/// [`project_to_depth_map_with`]); the evaluation ground truth uses `vel_depth = true`.
pub fn generate_depth_map_with(
    calib_dir: impl AsRef<Path>,
    velo_path: impl AsRef<Path>,
    cam: usize,
    vel_depth: bool,
) -> Result<DepthMap> {
    let dir = calib_dir.as_ref();
    let cam2cam = CamToCam::read(dir.join("calib_cam_to_cam.txt"))?;
    let velo2cam = VeloToCam::read(dir.join("calib_velo_to_cam.txt"))?;
    let points = read_velodyne(velo_path)?;
    project_to_depth_map_with(&cam2cam, &velo2cam, &points, cam, vel_depth)
}
