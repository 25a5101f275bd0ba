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
