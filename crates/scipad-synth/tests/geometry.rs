//! Issue 2's end-to-end proof of the geometry conventions: warping frame +1 into frame 0
//! with the ground-truth depth, intrinsics and relative pose (all read back through
//! `scipad-data`'s readers) reproduces frame 0, and deliberately wrong conventions do not.
//! Also: the Velodyne projection agrees with the dense ground truth.

mod common;

use std::sync::OnceLock;

use common::*;
use scipad_data::depth_png::read_depth_png;
use scipad_data::velodyne::generate_depth_map;
use scipad_synth::output::{depth_gt_path, velodyne_path, DATE};
use scipad_synth::{Preset, SynthSummary, Trajectory};

/// The threshold of issue 2: 2/255 in 8-bit units.
const THRESHOLD: f64 = 2.0;
const DRIVES: usize = 2;
const FRAMES: usize = 5;

fn tiny() -> &'static (tempfile::TempDir, SynthSummary) {
    static DS: OnceLock<(tempfile::TempDir, SynthSummary)> = OnceLock::new();
    DS.get_or_init(|| make(Preset::Tiny, 11, DRIVES, FRAMES, Trajectory::Generated))
}

/// `(mae, pixels, judgeable pixels)` of warping frame f+1 into frame f, per pair, over all
/// drives.
fn warp_all(
    root: &std::path::Path,
    drives: usize,
    frames: usize,
    conv: Conventions,
) -> Vec<(f64, usize, usize)> {
    let k = intrinsics(root);
    let mut out = Vec::new();
    for d in 0..drives {
        for f in 0..frames - 1 {
            let (tgt, src) = (load(root, d, f), load(root, d, f + 1));
            let mask = judgeable(k, &tgt, &src);
            let (mae, n) = warp_error(k, &tgt, &src, &mask, conv);
            out.push((mae, n, mask.iter().filter(|&&m| m).count()));
        }
    }
    out
}

fn mean_mae(r: &[(f64, usize, usize)]) -> f64 {
    let n: usize = r.iter().map(|x| x.1).sum();
    r.iter().map(|x| x.0 * x.1 as f64).sum::<f64>() / n as f64
}

#[test]
fn warp_reproduces_frame_zero_with_the_correct_conventions() {
    let (dir, s) = tiny();
    let r = warp_all(dir.path(), DRIVES, FRAMES, CORRECT);
    let pixels = s.width * s.height;
    for (i, (mae, n, judge)) in r.iter().enumerate() {
        println!("pair {i}: MAE {mae:.3}/255 over {n} pixels ({judge} judgeable of {pixels})");
        // Enough of the image must be judged for the check to mean anything.
        assert!(
            *n as f64 > 0.25 * pixels as f64,
            "pair {i}: only {n} judgeable pixels"
        );
        assert!(
            *mae < THRESHOLD,
            "pair {i}: MAE {mae:.3}/255 >= {THRESHOLD}/255"
        );
    }
}

/// Asserts that a wrong convention fails clearly: its mean error over all pairs is above
/// the threshold and at least 1.6 times the error of the correct conventions. (Single
/// pairs are not required to exceed it: the sub-pixel conventions shift the sample by 0.25
/// to 0.5 px, and on a pair with little texture that costs less than 2/255.)
fn assert_fails(name: &str, conv: Conventions) {
    let (dir, _) = tiny();
    let good = mean_mae(&warp_all(dir.path(), DRIVES, FRAMES, CORRECT));
    let r = warp_all(dir.path(), DRIVES, FRAMES, conv);
    let bad = mean_mae(&r);
    println!("{name}: MAE {bad:.3}/255 (correct: {good:.3}/255)");
    for (i, (mae, n, _)) in r.iter().enumerate() {
        assert!(*n > 0, "{name}: pair {i} has no pixels");
        println!("  pair {i}: {mae:.3}/255");
    }
    assert!(
        bad > THRESHOLD,
        "{name}: mean MAE {bad:.3}/255 is not above {THRESHOLD}/255"
    );
    assert!(
        bad > 1.6 * good,
        "{name}: mean MAE {bad:.3}/255 is not clearly above the correct {good:.3}/255"
    );
}

#[test]
fn warp_fails_with_the_inverted_pose() {
    assert_fails(
        "inverted pose",
        Conventions {
            invert_pose: true,
            ..CORRECT
        },
    );
}

/// A K error applied to both the back-projection and the projection cancels to first
/// order (for forward motion the flow `(u - cx) z / (z - tz)` does not depend on fx or
/// cx), so "K off by one pixel" is tested as the intrinsics of the source view being off.
#[test]
fn warp_fails_with_cx_off_by_one_pixel() {
    assert_fails(
        "cx + 1 px",
        Conventions {
            source_k_offset: (0.0, 1.0),
            ..CORRECT
        },
    );
}

#[test]
fn warp_fails_with_fx_off_by_one_pixel() {
    assert_fails(
        "fx + 1 px",
        Conventions {
            source_k_offset: (1.0, 0.0),
            ..CORRECT
        },
    );
}

#[test]
fn warp_fails_when_sampling_at_u_plus_half() {
    assert_fails(
        "sample at u + 0.5",
        Conventions {
            sampling: Sampling::HalfPixel,
            ..CORRECT
        },
    );
}

#[test]
fn warp_fails_with_mixed_align_corners() {
    assert_fails(
        "normalise by W-1, sample align_corners=false",
        Conventions {
            sampling: Sampling::MixedAlignCorners,
            ..CORRECT
        },
    );
}

/// Real KITTI trajectory (sequence 00 from `../shared/data`): the camera-0 poses get the
/// camera-2 offset of the calibration, and the warp still closes.
#[test]
fn warp_closes_on_a_real_kitti_trajectory() {
    let Some(shared) = shared_data() else {
        println!("SKIPPED: ../shared/data is absent (real KITTI poses not available)");
        return;
    };
    let traj = Trajectory::Kitti {
        poses_dir: shared.join("kitti/poses"),
        sequence: 0,
        start: 100,
        step: 1,
    };
    let (dir, _) = make(Preset::Tiny, 5, 1, 3, traj);
    for (i, (mae, n, _)) in warp_all(dir.path(), 1, 3, CORRECT).iter().enumerate() {
        println!("KITTI 00 pair {i}: MAE {mae:.3}/255 over {n} pixels");
        assert!(
            *n > 2000 && *mae < THRESHOLD,
            "pair {i}: MAE {mae:.3}/255 over {n} pixels"
        );
    }
}

/// Velodyne vs dense ground truth.
///
/// `generate_depth_map` puts a point at pixel `(round(u) - 1, round(v) - 1)` (KITTI's
/// 1-based MATLAB convention), so the dense GT pixel that sees the same surface is the one
/// at `(col + 1, row + 1)`; the point lies within half a pixel of that pixel's centre, so
/// its depth may differ from that pixel's GT by up to the depth change to the neighbouring
/// pixels (`slack`), plus GT quantisation (1/256 m) and float32 storage. The stored depth is
/// either the camera z (Monodepth2's default `vel_depth=False`) or the Velodyne x, which is
/// z + 0.27 m here: the test finds which one the reader uses and requires 95% of the points
/// to agree with it. The rest is parallax: the scanner sits 0.27 m behind and 8 cm above
/// the camera, so next to occlusion boundaries it sees surfaces the camera does not (the
/// same artefact as in KITTI's raw projected ground truth).
#[test]
fn velodyne_projection_agrees_with_dense_ground_truth() {
    let (dir, _) = tiny();
    let root = dir.path();
    let calib_dir = root.join(DATE);
    let mut diffs = Vec::new(); // (sparse - gt, slack)
    for d in 0..DRIVES {
        for f in 0..FRAMES {
            let sparse = generate_depth_map(&calib_dir, velodyne_path(root, d, f), 2)
                .expect("velodyne projection");
            let gt = read_depth_png(depth_gt_path(root, d, 2, f)).expect("gt");
            assert_eq!((sparse.width, sparse.height), (gt.width, gt.height));
            let (w, h) = (gt.width, gt.height);
            for r in 0..h - 2 {
                for c in 0..w - 2 {
                    let s = sparse.get(c, r) as f64;
                    let g = gt.get(c + 1, r + 1) as f64;
                    if s <= 0.0 || g <= 0.0 {
                        continue;
                    }
                    let mut slack: f64 = 0.0;
                    for (dc, dr) in [
                        (0, 1),
                        (2, 1),
                        (1, 0),
                        (1, 2),
                        (0, 0),
                        (2, 2),
                        (0, 2),
                        (2, 0),
                    ] {
                        let n = gt.get(c + dc, r + dr) as f64;
                        slack = slack.max(if n > 0.0 {
                            (n - g).abs()
                        } else {
                            f64::INFINITY
                        });
                    }
                    diffs.push((s - g, slack));
                }
            }
        }
    }
    assert!(
        diffs.len() > 1000,
        "only {} velodyne pixels with GT",
        diffs.len()
    );
    let mut sorted: Vec<f64> = diffs.iter().map(|x| x.0).collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let offset = if median.abs() < 0.1 { 0.0 } else { 0.27 };
    println!(
        "median sparse - GT = {median:.4} m over {} points: stored depth is {}",
        diffs.len(),
        if offset == 0.0 {
            "camera z"
        } else {
            "Velodyne x (z + 0.27 m)"
        }
    );
    assert!(
        (median - offset).abs() < 0.02,
        "median difference {median:.4} m matches neither z (0) nor x (0.27)"
    );
    let tol = |slack: f64| 0.5 * slack + 1.0 / 256.0 + 1e-3;
    let bad = diffs
        .iter()
        .filter(|(e, slack)| (e - offset).abs() > tol(*slack))
        .count();
    let frac = bad as f64 / diffs.len() as f64;
    println!(
        "{bad} of {} points outside the tolerance ({:.2}%)",
        diffs.len(),
        100.0 * frac
    );
    assert!(
        frac < 0.05,
        "{:.2}% of Velodyne points disagree with the dense GT",
        100.0 * frac
    );
}
