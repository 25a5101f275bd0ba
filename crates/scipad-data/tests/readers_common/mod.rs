//! Helpers shared by the reader tests: tiny KITTI-layout trees written into temp dirs.
#![allow(dead_code)]

use std::path::Path;

use scipad_data::calib::{CamToCam, OdometryCalib, RectifiedCamera, VeloToCam};

pub const W: u32 = 12;
pub const H: u32 = 4;

fn pixels(seed: u32) -> image::RgbImage {
    image::RgbImage::from_fn(W, H, |x, y| {
        image::Rgb([(x * 20 + seed) as u8, (y * 60) as u8, (seed * 7) as u8])
    })
}

/// Writes a tiny frame; the format follows the extension (`png` or `jpg`).
pub fn write_frame(path: &Path, seed: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    pixels(seed).save(path).unwrap();
}

/// A calibration whose cameras 2/3 have intrinsics fx 6, fy 8, cx 6, cy 2 on a 12x4 image.
pub fn cam_to_cam() -> CamToCam {
    let cam = |tx: f64| RectifiedCamera {
        p_rect: [
            [6.0, 0.0, 6.0, tx],
            [0.0, 8.0, 2.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
        s_rect: [W as f64, H as f64],
        k: None,
    };
    CamToCam {
        cameras: [cam(0.0), cam(-300.0), cam(30.0), cam(-270.0)],
        r_rect_00: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    }
}

/// KITTI Raw: `<root>/2011_09_26/2011_09_26_drive_0001_sync/image_0{2,3}/data/%010d.<ext>`
/// for frames `0..n`, plus both calibration files.
pub fn raw_tree(root: &Path, n: u32, ext: &str) {
    let date = root.join("2011_09_26");
    std::fs::create_dir_all(&date).unwrap();
    std::fs::write(
        date.join("calib_cam_to_cam.txt"),
        cam_to_cam().to_kitti_text(),
    )
    .unwrap();
    let v = VeloToCam {
        r: [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]],
        t: [0.0, 0.0, 0.0],
    };
    std::fs::write(date.join("calib_velo_to_cam.txt"), v.to_kitti_text()).unwrap();
    for side in ["image_02", "image_03"] {
        for f in 0..n {
            write_frame(
                &date.join(format!(
                    "2011_09_26_drive_0001_sync/{side}/data/{f:010}.{ext}"
                )),
                f,
            );
        }
    }
}

/// KITTI Odometry: `sequences/03/image_{2,3}/%06d.png` for frames `0..n`, and `calib.txt`.
pub fn odometry_tree(root: &Path, n: u32) {
    let seq = root.join("sequences/03");
    std::fs::create_dir_all(&seq).unwrap();
    let c = cam_to_cam();
    let calib = OdometryCalib {
        p: [
            c.cameras[0].p_rect,
            c.cameras[1].p_rect,
            c.cameras[2].p_rect,
            c.cameras[3].p_rect,
        ],
        tr: None,
    };
    std::fs::write(seq.join("calib.txt"), calib.to_kitti_text()).unwrap();
    for side in ["image_2", "image_3"] {
        for f in 0..n {
            write_frame(&seq.join(format!("{side}/{f:06}.png")), f);
        }
    }
}

/// `calib_cam_to_cam.txt` of KITTI Raw 2011_09_26, cameras 00 and 02 as published
/// (01 and 03 reuse plausible values: only the format matters here).
pub const CAM_TO_CAM: &str = "calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
R_00: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T_00: 2.573699e-16 -1.059758e-16 1.614870e-16
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_01: 1.242000e+03 3.750000e+02
P_rect_01: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
";

pub const VELO_TO_CAM: &str = "calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
";
