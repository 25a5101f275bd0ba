//! Velodyne scans and the Monodepth2-exact projection to a sparse depth map.
//!
//! The calibration is built by hand so that every projected coordinate is an exact binary
//! fraction: with `P_rect_02 = [[100, 0, 10, 0], [0, 100, 5, 0], [0, 0, 1, 0]]`,
//! `R_rect_00 = I` and Velodyne -> camera `x_c = -y, y_c = -z, z_c = x + 0.5`, a point
//! `(x, y, z)` lands at `u = 10 - 100 y / (x + 0.5)`, `v = 5 - 100 z / (x + 0.5)` with depth
//! `x + 0.5`, on a 20x10 image (`S_rect_02 = 20 10`). Pixel = `round_half_even(u) - 1`.

use scipad_data::calib::{CamToCam, RectifiedCamera, VeloToCam};
use scipad_data::velodyne::{
    encode_velodyne, generate_depth_map, generate_depth_map_with, parse_velodyne,
    project_to_depth_map, read_velodyne, write_velodyne,
};
use scipad_data::DataError;

mod readers_common;

const W: usize = 20;
const H: usize = 10;

fn calib() -> (CamToCam, VeloToCam) {
    let p = |cx: f64| {
        [
            [100.0, 0.0, cx, 0.0],
            [0.0, 100.0, 5.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ]
    };
    let cam = |cx: f64| RectifiedCamera {
        p_rect: p(cx),
        s_rect: [W as f64, H as f64],
        k: None,
    };
    let cam2cam = CamToCam {
        // Camera 3 has cx = 11, to check that `cam` picks P_rect_03.
        cameras: [cam(10.0), cam(10.0), cam(10.0), cam(11.0)],
        r_rect_00: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    let velo2cam = VeloToCam {
        r: [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]],
        t: [0.0, 0.0, 0.5],
    };
    (cam2cam, velo2cam)
}

/// Expected values worked out by hand (see the module doc), as (col, row, depth).
#[test]
fn hand_computed_depth_map() {
    let (c, v) = calib();
    let points = [
        // u = 10 - 7.5 = 2.5 -> round half to even 2 -> col 1 (half away from zero would give col 2);
        // v = 5 - 1.25 = 3.75 -> row 3; depth 10.
        [9.5, 0.75, 0.125, 0.3],
        // u = 7.5 -> 8 -> col 7; v = 2.5 -> 2 -> row 1.
        [9.5, 0.25, 0.25, 0.9],
        // u = 12.5 -> 12 -> col 11; v = 6.25 -> row 5.
        [9.5, -0.25, -0.125, 0.0],
        // Two points, one pixel: u = 15 -> col 14, v = 7.5 -> 8 -> row 7; depths 5 then 10.
        // NumPy's assignment keeps the later (10); the duplicate pass keeps the nearest (5).
        [4.5, -0.25, -0.125, 0.0],
        [9.5, -0.5, -0.25, 0.0],
        // u = 512.5 / 25 = 20.5 -> 20 -> col 19 = w - 1: kept only with half-to-even; v = 5 -> row 4.
        [24.5, -2.625, 0.0, 0.0],
        // Behind the Velodyne (x < 0): dropped even though it would project inside.
        [-9.5, 0.75, 0.125, 0.0],
        // u = 10 + 12.5 = 22.5 -> col 21 >= w: dropped.
        [1.5, -0.25, 0.0, 0.0],
        // v = 5 - 100 * 0.75 / 10 = -2.5 -> row -3: dropped.
        [9.5, 0.0, 0.75, 0.0],
        // u = 10 - 25 * 0.375 = 0.625 -> 1 -> col 0: kept (left edge); v = 5 - 25 * 0.125 = 1.875 -> row 1.
        [3.5, 0.375, 0.125, 0.0],
    ];
    let map = project_to_depth_map(&c, &v, &points, 2).unwrap();
    assert_eq!((map.width, map.height), (W, H));
    let expected = [
        (1, 3, 10.0f32),
        (7, 1, 10.0),
        (11, 5, 10.0),
        (14, 7, 5.0),
        (19, 4, 25.0),
        (0, 1, 4.0),
    ];
    for &(col, row, d) in &expected {
        assert_eq!(map.get(col, row), d, "pixel col {col} row {row}");
    }
    assert_eq!(
        map.valid_count(),
        expected.len(),
        "no other pixel has a depth"
    );
    assert_eq!(
        map.get(2, 3),
        0.0,
        "half away from zero would have put the first point here"
    );

    // Camera 3 (cx = 11): the first point moves to u = 3.5 -> 4 (even) -> col 3.
    let map3 = project_to_depth_map(&c, &v, &points[..1], 3).unwrap();
    assert_eq!(map3.get(3, 3), 10.0);
    assert_eq!(map3.valid_count(), 1);
}

/// Monodepth2 finds duplicates with `sub2ind = row * (w - 1) + col - 1`, under which pixel
/// (row 4, col 19) and pixel (row 5, col 0) collide: the pixel of the group's *first*
/// point gets the group's minimum depth. We reproduce it so maps match theirs exactly.
#[test]
fn reproduces_monodepth2_sub2ind_collision() {
    let (c, v) = calib();
    let e = [24.5f32, -2.625, 0.0, 0.0]; // row 4, col 19, depth 25
    let f = [3.5f32, 0.375, -0.046875, 0.0]; // u 0.625 -> col 0, v 6.171875 -> row 5, depth 4
    let map = project_to_depth_map(&c, &v, &[e, f], 2).unwrap();
    assert_eq!(
        map.get(19, 4),
        4.0,
        "first point's pixel takes the group minimum"
    );
    assert_eq!(map.get(0, 5), 4.0);
    let map = project_to_depth_map(&c, &v, &[f, e], 2).unwrap();
    assert_eq!(map.get(0, 5), 4.0);
    assert_eq!(map.get(19, 4), 25.0, "the second pixel keeps its own value");
}

/// A pseudo-random cloud (away from the two edge columns where the sub2ind quirk acts),
/// against a plain per-pixel-minimum reference written here.
#[test]
fn random_cloud_matches_reference() {
    let (c, v) = calib();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut points = Vec::new();
    for _ in 0..3000 {
        let x = -5.0 + 60.0 * next();
        let u = 1.6 + 16.8 * next();
        let vv = -3.0 + 16.0 * next();
        let y = (10.0 - u) * (x + 0.5) / 100.0;
        let z = (5.0 - vv) * (x + 0.5) / 100.0;
        points.push([x as f32, y as f32, z as f32, next() as f32]);
    }
    let map = project_to_depth_map(&c, &v, &points, 2).unwrap();
    let mut reference = vec![0.0f64; W * H];
    let mut seen = [false; W * H];
    for p in &points {
        if p[0] < 0.0 {
            continue;
        }
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        let depth = x + 0.5;
        let u = (10.0 * x - 100.0 * y + 5.0) / depth;
        let vv = (5.0 * x - 100.0 * z + 2.5) / depth;
        let (col, row) = (u.round_ties_even() - 1.0, vv.round_ties_even() - 1.0);
        if col < 0.0 || row < 0.0 || col >= W as f64 || row >= H as f64 {
            continue;
        }
        let i = row as usize * W + col as usize;
        if !seen[i] || depth < reference[i] {
            reference[i] = depth;
            seen[i] = true;
        }
    }
    let reference: Vec<f32> = reference.iter().map(|&d| d as f32).collect();
    assert!(reference.iter().filter(|&&d| d > 0.0).count() > 50);
    assert_eq!(map.data, reference);
}

#[test]
fn generate_depth_map_reads_files() {
    let dir = tempfile::tempdir().unwrap();
    let (c, v) = calib();
    std::fs::write(dir.path().join("calib_cam_to_cam.txt"), c.to_kitti_text()).unwrap();
    std::fs::write(dir.path().join("calib_velo_to_cam.txt"), v.to_kitti_text()).unwrap();
    let scan = dir.path().join("0000000000.bin");
    let points = [[9.5f32, 0.75, 0.125, 0.3], [4.5, -0.25, -0.125, 0.7]];
    write_velodyne(&scan, &points).unwrap();
    assert_eq!(read_velodyne(&scan).unwrap(), points.to_vec());
    let map = generate_depth_map(dir.path(), &scan, 2).unwrap();
    assert_eq!(map.get(1, 3), 10.0);
    assert_eq!(map.get(14, 7), 5.0);
    assert_eq!(map.valid_count(), 2);
    // vel_depth: the same pixels hold the Velodyne forward distance x instead of camera z.
    let vel = generate_depth_map_with(dir.path(), &scan, 2, true).unwrap();
    assert_eq!(vel.get(1, 3), 9.5);
    assert_eq!(vel.get(14, 7), 4.5);
    assert_eq!(vel.valid_count(), 2);
}

#[test]
fn lidar_size_not_multiple_of_16_names_file_and_size() {
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("0000000042.bin");
    let mut bytes = encode_velodyne(&[[1.0, 2.0, 3.0, 0.5]; 3]);
    bytes.truncate(40);
    std::fs::write(&scan, &bytes).unwrap();
    let err = read_velodyne(&scan).unwrap_err();
    assert!(matches!(err, DataError::Format { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains("0000000042.bin") && msg.contains("40 bytes") && msg.contains("16"),
        "{msg}"
    );
    assert_eq!(
        parse_velodyne("x.bin", &[]).unwrap(),
        Vec::<[f32; 4]>::new()
    );
    let (c, v) = calib();
    assert!(
        project_to_depth_map(&c, &v, &[], 4).is_err(),
        "camera 4 does not exist"
    );
    let mut huge = c.clone();
    huge.cameras[2].s_rect = [1e9, 1e9];
    assert!(
        project_to_depth_map(&huge, &v, &[], 2).is_err(),
        "a corrupt size is refused, not allocated"
    );
}

/// A NumPy transcription of Monodepth2's `kitti_utils.generate_depth_map` (both `vel_depth`
/// settings), written from its published steps; used only by the cross-check below.
const NUMPY_REFERENCE: &str = r#"
import sys
from collections import Counter
import numpy as np

calib_dir, scan, cam, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
vel_depth = sys.argv[5] == '1'

def read_calib(path):
    data = {}
    for line in open(path):
        key, value = line.split(':', 1)
        value = value.strip()
        try:
            data[key] = np.array([float(t) for t in value.split(' ')])
        except ValueError:
            data[key] = value
    return data

c2c = read_calib(calib_dir + '/calib_cam_to_cam.txt')
v2c = read_calib(calib_dir + '/calib_velo_to_cam.txt')
velo2cam = np.vstack((np.hstack((v2c['R'].reshape(3, 3), v2c['T'][..., np.newaxis])), np.array([0, 0, 0, 1.0])))
im_shape = c2c['S_rect_02'][::-1].astype(np.int32)
r_cam2rect = np.eye(4)
r_cam2rect[:3, :3] = c2c['R_rect_00'].reshape(3, 3)
p_rect = c2c['P_rect_0' + str(cam)].reshape(3, 4)
p_velo2im = np.dot(np.dot(p_rect, r_cam2rect), velo2cam)
velo = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
velo[:, 3] = 1.0
velo = velo[velo[:, 0] >= 0, :]
pts = np.dot(p_velo2im, velo.T).T
pts[:, :2] = pts[:, :2] / pts[:, 2][..., np.newaxis]
if vel_depth:
    pts[:, 2] = velo[:, 0]
pts[:, 0] = np.round(pts[:, 0]) - 1
pts[:, 1] = np.round(pts[:, 1]) - 1
keep = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < im_shape[1]) & (pts[:, 1] < im_shape[0])
pts = pts[keep, :]
depth = np.zeros(im_shape[:2])
depth[pts[:, 1].astype(int), pts[:, 0].astype(int)] = pts[:, 2]
inds = pts[:, 1] * (depth.shape[1] - 1) + pts[:, 0] - 1
for dd in [i for i, n in Counter(inds).items() if n > 1]:
    sel = np.where(inds == dd)[0]
    depth[int(pts[sel[0], 1]), int(pts[sel[0], 0])] = pts[sel, 2].min()
depth[depth < 0] = 0
depth.astype(np.float32).tofile(out)
"#;

/// Bit-for-bit agreement with NumPy on a 120k-point synthetic scan and the real
/// 2011_09_26 calibration, for cameras 2 and 3.
#[test]
#[ignore = "needs python3 with numpy (not in CI); run with --ignored to cross-check against NumPy"]
fn matches_numpy_reference_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("calib_cam_to_cam.txt"),
        readers_common::CAM_TO_CAM,
    )
    .unwrap();
    std::fs::write(
        dir.path().join("calib_velo_to_cam.txt"),
        readers_common::VELO_TO_CAM,
    )
    .unwrap();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u32 << 24) as f32
    };
    // A rough driving scene: points out to 80 m all around, ground to 1.5 m above the sensor.
    let points: Vec<[f32; 4]> = (0..120_000)
        .map(|_| {
            [
                -80.0 + 160.0 * next(),
                -40.0 + 80.0 * next(),
                -2.5 + 4.0 * next(),
                next(),
            ]
        })
        .collect();
    let scan = dir.path().join("0000000000.bin");
    write_velodyne(&scan, &points).unwrap();
    for (cam, vel_depth) in [(2usize, false), (3, false), (2, true)] {
        let out = dir.path().join(format!("numpy_{cam}_{vel_depth}.f32"));
        let status = std::process::Command::new("python3")
            .args(["-c", NUMPY_REFERENCE])
            .arg(dir.path())
            .arg(&scan)
            .arg(cam.to_string())
            .arg(&out)
            .arg(if vel_depth { "1" } else { "0" })
            .status()
            .expect("python3 runs");
        assert!(
            status.success(),
            "the NumPy reference failed (is numpy installed?)"
        );
        let bytes = std::fs::read(&out).unwrap();
        let reference: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let map = generate_depth_map_with(dir.path(), &scan, cam, vel_depth).unwrap();
        assert_eq!((map.width, map.height), (1242, 375));
        assert!(map.valid_count() > 5_000, "{}", map.valid_count());
        let differing = map
            .data
            .iter()
            .zip(&reference)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        println!(
            "camera {cam}, vel_depth {vel_depth}: {} valid pixels, {differing} differ from NumPy",
            map.valid_count()
        );
        assert_eq!(differing, 0);
    }
}
