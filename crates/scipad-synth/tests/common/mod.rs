//! Shared by the integration tests: generate a small dataset once, read it back through
//! `scipad-data`'s readers, and warp frames with explicit conventions.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use scipad_data::calib::CamToCam;
use scipad_data::decode::decode_file;
use scipad_data::depth_png::read_depth_png;
use scipad_data::odometry::read_poses;
use scipad_synth::output::{
    depth_gt_path, moving_mask_path, poses_cam2_path, raw_image_path, DATE,
};
use scipad_synth::{generate, Preset, SynthOptions, SynthSummary, Trajectory};

/// Generates a dataset into a fresh temporary folder.
pub fn make(
    preset: Preset,
    seed: u64,
    drives: usize,
    frames: usize,
    trajectory: Trajectory,
) -> (tempfile::TempDir, SynthSummary) {
    let dir = tempfile::tempdir().expect("temp dir");
    let mut opts = SynthOptions::new(dir.path());
    opts.preset = preset;
    opts.seed = seed;
    opts.drives = drives;
    opts.frames_per_drive = frames;
    opts.trajectory = trajectory;
    let summary = generate(&opts, &|_, _| {}).expect("generate");
    (dir, summary)
}

/// `../shared/data` relative to the repository root, if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    p.exists().then_some(p)
}

/// Row-major 4x4 rigid transform.
pub type M4 = [[f64; 4]; 4];

pub fn mul(a: &M4, b: &M4) -> M4 {
    let mut r = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            r[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// Inverse of a rigid transform (R^T, -R^T t); poses read back are orthonormal to 1e-6.
pub fn inv(m: &M4) -> M4 {
    let mut r = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = m[j][i];
        }
    }
    for i in 0..3 {
        r[i][3] = -(0..3).map(|k| m[k][i] * m[k][3]).sum::<f64>();
    }
    r[3][3] = 1.0;
    r
}

/// One camera-2 frame read back from disk.
pub struct Frame {
    pub w: usize,
    pub h: usize,
    /// RGB8 `[h, w, 3]`.
    pub rgb: Vec<u8>,
    /// z-depth, 0 = invalid, `[h, w]`.
    pub depth: Vec<f32>,
    /// true where a moving car touches the pixel, `[h, w]`.
    pub moving: Vec<bool>,
    /// `T_w_c2`.
    pub pose: M4,
}

/// Intrinsics `(fx, fy, cx, cy)` of image_02 from `calib_cam_to_cam.txt` (`P_rect_02`).
pub fn intrinsics(root: &Path) -> (f64, f64, f64, f64) {
    let c = CamToCam::read(root.join(DATE).join("calib_cam_to_cam.txt")).expect("calib");
    let p = c.cameras[2].p_rect;
    (p[0][0], p[1][1], p[0][2], p[1][2])
}

fn read_mask(path: &Path) -> Vec<bool> {
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(path).expect("mask"),
    ));
    let mut r = dec.read_info().expect("mask png");
    let mut buf = vec![0; r.output_buffer_size().expect("size")];
    let info = r.next_frame(&mut buf).expect("mask frame");
    buf[..info.buffer_size()].iter().map(|&v| v > 0).collect()
}

/// Frame `f` of drive `d` (0-based) through the real readers: image decoder, depth PNG
/// reader, pose reader (the extra `poses_cam2.txt` has the KITTI pose format).
pub fn load(root: &Path, d: usize, f: usize) -> Frame {
    let img = decode_file(&raw_image_path(root, d, 2, f)).expect("image");
    let depth = read_depth_png(depth_gt_path(root, d, 2, f)).expect("depth");
    let poses = read_poses(poses_cam2_path(root, d)).expect("poses");
    assert_eq!(
        (img.width as usize, img.height as usize),
        (depth.width, depth.height)
    );
    Frame {
        w: depth.width,
        h: depth.height,
        rgb: img.data,
        depth: depth.data,
        moving: read_mask(&moving_mask_path(root, d, 2, f)),
        pose: poses[f],
    }
}

/// How pixel coordinates become sample positions in the source image.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sampling {
    /// Correct: pixel centres at integer coordinates, sample at `(u, v)`.
    Centres,
    /// Wrong: sample at `(u + 0.5, v + 0.5)` (treating centres as `j + 0.5`).
    HalfPixel,
    /// Wrong: normalise by `W - 1` (align_corners = true) but sample with
    /// align_corners = false, i.e. at `u W / (W - 1) - 0.5` (Monodepth2 + PyTorch >= 1.3).
    MixedAlignCorners,
}

/// Everything the warp is parametrised by.
#[derive(Clone, Copy, Debug)]
pub struct Conventions {
    /// Use `T_0_1` (the inverse) instead of `T_1_0` to move points into frame +1.
    pub invert_pose: bool,
    /// Added to `(fx, cx)` of the intrinsics used to project into the source frame.
    pub source_k_offset: (f64, f64),
    pub sampling: Sampling,
}

pub const CORRECT: Conventions = Conventions {
    invert_pose: false,
    source_k_offset: (0.0, 0.0),
    sampling: Sampling::Centres,
};

/// Bilinear sample of RGB8 at continuous pixel position (x, y), centres at integers.
/// `None` outside `[0, W-1] x [0, H-1]`.
fn bilinear(f: &Frame, x: f64, y: f64) -> Option<[f64; 3]> {
    if !(x >= 0.0 && y >= 0.0 && x <= (f.w - 1) as f64 && y <= (f.h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (
        (x.floor() as usize).min(f.w - 2),
        (y.floor() as usize).min(f.h - 2),
    );
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let px = |xx: usize, yy: usize, c: usize| f.rgb[(yy * f.w + xx) * 3 + c] as f64;
    Some(std::array::from_fn(|c| {
        let top = px(x0, y0, c) * (1.0 - ax) + px(x0 + 1, y0, c) * ax;
        let bot = px(x0, y0 + 1, c) * (1.0 - ax) + px(x0 + 1, y0 + 1, c) * ax;
        top * (1.0 - ay) + bot * ay
    }))
}

/// Projection of target pixel (j, i) with depth z into the source frame: `(u, v, z_src)`.
fn project(
    k: (f64, f64, f64, f64),
    t_src_tgt: &M4,
    j: usize,
    i: usize,
    z: f64,
    kofs: (f64, f64),
) -> (f64, f64, f64) {
    let (fx, fy, cx, cy) = k;
    let p = [(j as f64 - cx) / fx * z, (i as f64 - cy) / fy * z, z];
    let q: [f64; 3] = std::array::from_fn(|r| {
        (0..3).map(|c| t_src_tgt[r][c] * p[c]).sum::<f64>() + t_src_tgt[r][3]
    });
    (
        (fx + kofs.0) * q[0] / q[2] + cx + kofs.1,
        fy * q[1] / q[2] + cy,
        q[2],
    )
}

/// The pixels on which a warp of `src` into `tgt` can be judged, decided with the correct
/// geometry: valid GT depth, no moving car in the target pixel, not at a depth edge of the
/// target (its colour mixes two surfaces), projection inside the source image, no moving car
/// among the 4 source pixels sampled, and all 4 with a GT depth within 3% + 5 cm of the
/// projected depth (otherwise the point is occluded in the source, or sits on an edge).
pub fn judgeable(k: (f64, f64, f64, f64), tgt: &Frame, src: &Frame) -> Vec<bool> {
    let t = mul(&inv(&src.pose), &tgt.pose);
    let (w, h) = (tgt.w, tgt.h);
    let mut ok = vec![false; w * h];
    for i in 1..h - 1 {
        for j in 1..w - 1 {
            let idx = i * w + j;
            let z = tgt.depth[idx] as f64;
            if z <= 0.0 || tgt.moving[idx] {
                continue;
            }
            let edge = [idx - 1, idx + 1, idx - w, idx + w]
                .iter()
                .any(|&n| tgt.depth[n] <= 0.0 || (tgt.depth[n] as f64 - z).abs() > 0.03 * z + 0.05);
            if edge {
                continue;
            }
            let (u, v, zs) = project(k, &t, j, i, z, (0.0, 0.0));
            if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) || zs <= 0.1 {
                continue;
            }
            let (x0, y0) = (
                (u.floor() as usize).min(w - 2),
                (v.floor() as usize).min(h - 2),
            );
            let visible = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)]
                .iter()
                .all(|&(x, y)| {
                    let n = y * w + x;
                    let d = src.depth[n] as f64;
                    !src.moving[n] && d > 0.0 && (d - zs).abs() <= 0.03 * zs + 0.05
                });
            ok[idx] = visible;
        }
    }
    ok
}

/// Mean absolute error (in 0..255 units, over channels) between the target and the source
/// warped into it with conventions `conv`, over the `mask` pixels whose sample falls
/// inside the source image. Returns `(mae, pixels used)`.
pub fn warp_error(
    k: (f64, f64, f64, f64),
    tgt: &Frame,
    src: &Frame,
    mask: &[bool],
    conv: Conventions,
) -> (f64, usize) {
    let t_src_tgt = mul(&inv(&src.pose), &tgt.pose);
    let t = if conv.invert_pose {
        inv(&t_src_tgt)
    } else {
        t_src_tgt
    };
    let (w, h) = (tgt.w as f64, tgt.h as f64);
    let (mut sum, mut n) = (0.0, 0usize);
    for i in 0..tgt.h {
        for j in 0..tgt.w {
            let idx = i * tgt.w + j;
            if !mask[idx] {
                continue;
            }
            let (u, v, zs) = project(k, &t, j, i, tgt.depth[idx] as f64, conv.source_k_offset);
            if zs <= 0.0 {
                continue;
            }
            let (x, y) = match conv.sampling {
                Sampling::Centres => (u, v),
                Sampling::HalfPixel => (u + 0.5, v + 0.5),
                Sampling::MixedAlignCorners => (u * w / (w - 1.0) - 0.5, v * h / (h - 1.0) - 0.5),
            };
            if let Some(c) = bilinear(src, x, y) {
                for ch in 0..3 {
                    sum += (c[ch] - tgt.rgb[idx * 3 + ch] as f64).abs();
                }
                n += 1;
            }
        }
    }
    (sum / (3 * n.max(1)) as f64, n)
}
