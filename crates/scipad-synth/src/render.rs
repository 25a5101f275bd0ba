//! Ray casting of camera images and Velodyne scans.
//!
//! Camera convention: pixel (col j, row i) has its centre at `(u, v) = (j, i)` and looks
//! along `d_cam = ((u - cx) / fx, (v - cy) / fy, 1)`. Colour is the mean of a 3x3 grid of
//! rays at offsets {-1/3, 0, +1/3} px around the centre (a box filter of one pixel); depth
//! and class come from the centre ray alone, so the depth of pixel (j, i) is exactly the
//! z-depth of the point seen through `(j, i)`.

use crate::math::{Pose, Vec3};
use crate::rig::Intrinsics;
use crate::scene::{Class, Obb, Scene};

/// Depths at or beyond this are not representable in a KITTI uint16 depth PNG (x256).
pub const MAX_DEPTH: f64 = 255.0;
/// Objects farther than this are not considered (the ground still is).
const VIEW_RANGE: f64 = 400.0;
/// Velodyne maximum range (HDL-64E: 120 m).
pub const LIDAR_RANGE: f64 = 120.0;

/// One rendered camera view.
pub struct CameraImage {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB8, `[height, width, 3]`.
    pub rgb: Vec<u8>,
    /// z-depth in metres, `[height, width]`; 0 where invalid (sky, beyond `MAX_DEPTH`).
    pub depth: Vec<f32>,
    /// [`Class`] per pixel (centre ray), `[height, width]`.
    pub class: Vec<u8>,
    /// 255 where any of the 9 rays of the pixel saw a moving car, else 0.
    pub moving: Vec<u8>,
}

/// Renders the view of a camera with pose `T_w_c` through intrinsics `k`.
pub fn render_camera(
    scene: &Scene,
    boxes: &[Obb],
    cam: &Pose,
    k: &Intrinsics,
    width: usize,
    height: usize,
) -> CameraImage {
    let forward = cam.r.col(2);
    let visible = Scene::cull(boxes, cam.t, Some(forward), VIEW_RANGE);
    let n = width * height;
    let mut img = CameraImage {
        width,
        height,
        rgb: vec![0; n * 3],
        depth: vec![0.0; n],
        class: vec![0; n],
        moving: vec![0; n],
    };
    const OFF: [f64; 3] = [-1.0 / 3.0, 0.0, 1.0 / 3.0];
    let pixel_angle = 1.0 / k.fx.min(k.fy);
    for i in 0..height {
        for j in 0..width {
            let mut acc = [0.0f64; 3];
            let idx = i * width + j;
            for (si, sy) in OFF.iter().enumerate() {
                for (sj, sx) in OFF.iter().enumerate() {
                    let u = j as f64 + sx;
                    let v = i as f64 + sy;
                    let d_cam = Vec3((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
                    let d = cam.rotate(d_cam);
                    let centre = si == 1 && sj == 1;
                    match scene.trace(&visible, cam.t, d, f64::INFINITY) {
                        Some(hit) => {
                            let dist = hit.t * d.norm();
                            // Footprint: the geometric mean of the pixel's extent across
                            // (dist * angle) and along (/ cos) the view direction, so grazing
                            // surfaces keep detail across; the 3x3 rays take care of the rest.
                            let cos = (hit.normal.dot(d) / d.norm()).abs().max(0.05);
                            let footprint = dist * pixel_angle / cos.sqrt();
                            let s = scene.shade(boxes, &hit, footprint);
                            for c in 0..3 {
                                acc[c] += s.rgb[c];
                            }
                            if let crate::scene::Surface::Box { index, .. } = hit.surface {
                                if boxes[index].moving {
                                    img.moving[idx] = 255;
                                }
                            }
                            if centre {
                                // t is in units of d_cam, whose z is 1: t is the z-depth.
                                img.depth[idx] = if hit.t < MAX_DEPTH { hit.t as f32 } else { 0.0 };
                                img.class[idx] = s.class as u8;
                            }
                        }
                        None => {
                            let s = scene.sky(d);
                            for c in 0..3 {
                                acc[c] += s[c];
                            }
                            if centre {
                                img.class[idx] = Class::Sky as u8;
                            }
                        }
                    }
                }
            }
            for c in 0..3 {
                img.rgb[idx * 3 + c] = (acc[c] / 9.0 * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    img
}

/// Simulated Velodyne HDL-64E.
#[derive(Clone, Copy, Debug)]
pub struct LidarModel {
    /// 64 beams evenly spaced between these elevations (degrees).
    pub elevation_top: f64,
    pub elevation_bottom: f64,
    pub beams: usize,
    /// Horizontal step (degrees); one full turn, taken at one instant.
    pub azimuth_step: f64,
}

impl LidarModel {
    pub fn hdl64(azimuth_step: f64) -> LidarModel {
        LidarModel {
            elevation_top: 2.0,
            elevation_bottom: -24.8,
            beams: 64,
            azimuth_step,
        }
    }
}

/// One scan from a Velodyne with pose `T_w_velo`: points `[x, y, z, reflectance]` in the
/// Velodyne frame (x forward, y left, z up), ordered by azimuth then beam (top first).
pub fn scan_lidar(scene: &Scene, boxes: &[Obb], velo: &Pose, model: &LidarModel) -> Vec<[f32; 4]> {
    let visible = Scene::cull(boxes, velo.t, None, LIDAR_RANGE + 10.0);
    let steps = (360.0 / model.azimuth_step).round() as usize;
    let mut out = Vec::with_capacity(steps * model.beams);
    for a in 0..steps {
        let az = (a as f64 * model.azimuth_step).to_radians();
        for b in 0..model.beams {
            let el = (model.elevation_top
                - (model.elevation_top - model.elevation_bottom) * b as f64
                    / (model.beams - 1) as f64)
                .to_radians();
            let dv = Vec3(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let d = velo.rotate(dv);
            if let Some(hit) = scene.trace(&visible, velo.t, d, LIDAR_RANGE) {
                let s = scene.shade(boxes, &hit, 0.05);
                let p = dv * hit.t;
                out.push([p.0 as f32, p.1 as f32, p.2 as f32, s.reflectance as f32]);
            }
        }
    }
    out
}
