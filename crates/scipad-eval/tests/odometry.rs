//! KITTI odometry metrics against hand-computed values, pose-file handling, and the real
//! KITTI trajectories 09 and 10 (skipped when `../shared/data/kitti/poses` is absent).

#![allow(clippy::needless_range_loop)] // index loops over 3x3 matrices read clearest

use std::path::{Path, PathBuf};

use scipad_eval::odometry::{
    axis_angle, evaluate_odometry, read_kitti_poses, snippet, snippet_ate, umeyama,
    write_kitti_poses, Alignment, OdometryError, OdometryReport, Pose, Similarity, Vec3, IDENTITY3,
    SEGMENT_LENGTHS,
};

const POSES_DIR: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../../shared/data/kitti/poses"
);

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

macro_rules! assert_close {
    ($a:expr, $b:expr, $tol:expr) => {{
        let (a, b): (f64, f64) = ($a, $b);
        assert!(
            close(a, b, $tol),
            "{} = {a} but expected {} = {b}",
            stringify!($a),
            stringify!($b)
        );
    }};
}

/// splitmix64, for deterministic noise without a dependency.
struct Rng(u64);
impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0 // uniform in [-1, 1)
    }
}

/// Straight line along +z (KITTI's forward axis), 1 m a frame, identity rotations.
fn straight_line(n: usize) -> Vec<Pose> {
    (0..n)
        .map(|k| Pose::from_translation([0.0, 0.0, k as f64]))
        .collect()
}

/// A smooth 3D drive: forward 1 m a frame with slowly varying yaw and pitch.
fn curvy(n: usize) -> Vec<Pose> {
    let mut poses = vec![Pose::IDENTITY];
    for k in 1..n {
        let t = k as f64;
        let step = Pose::new(
            mat(
                axis_angle([0.0, 1.0, 0.0], 0.03 * (0.011 * t).sin()),
                axis_angle([1.0, 0.0, 0.0], 0.004 * (0.023 * t).cos()),
            ),
            [0.0, 0.0, 1.0],
        );
        let next = poses[k - 1].compose(&step);
        poses.push(next);
    }
    poses
}

fn mat(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    Pose::new(a, [0.0; 3])
        .compose(&Pose::new(b, [0.0; 3]))
        .rotation
}

/// `x ↦ s R x + t` applied to a whole trajectory as a change of world frame.
fn similarity_of(poses: &[Pose], sim: &Similarity) -> Vec<Pose> {
    let rigid = Pose::new(sim.rotation, sim.translation);
    poses
        .iter()
        .map(|p| {
            rigid.compose(&Pose::new(
                p.rotation,
                [
                    p.translation[0] * sim.scale,
                    p.translation[1] * sim.scale,
                    p.translation[2] * sim.scale,
                ],
            ))
        })
        .collect()
}

/// Visual-odometry-like drift: each frame-to-frame motion gets a small rotation and a
/// translation scale/offset error, then the motions are chained again.
fn drift(poses: &[Pose], seed: u64) -> Vec<Pose> {
    let mut rng = Rng(seed);
    let mut out = vec![poses[0]];
    for k in 1..poses.len() {
        let rel = poses[k - 1].relative_to(&poses[k]);
        let axis = [rng.next_f64(), rng.next_f64(), rng.next_f64()];
        let noise_rot = axis_angle(axis, 2e-3 * (1.0 + rng.next_f64()));
        let s = 1.0 + 0.02 * rng.next_f64();
        let t = [
            rel.translation[0] * s + 0.01 * rng.next_f64(),
            rel.translation[1] * s + 0.01 * rng.next_f64(),
            rel.translation[2] * s + 0.01 * rng.next_f64(),
        ];
        let noisy = Pose::new(mat(noise_rot, rel.rotation), t);
        let next = out[k - 1].compose(&noisy);
        out.push(next);
    }
    out
}

/// The devkit's segment rule re-stated for the tests: `(first, last)` pairs.
fn devkit_segments(gt: &[Pose]) -> Vec<(usize, usize, f64)> {
    let mut dist = vec![0.0];
    for k in 1..gt.len() {
        let d: Vec3 = std::array::from_fn(|i| gt[k].translation[i] - gt[k - 1].translation[i]);
        dist.push(dist[k - 1] + (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt());
    }
    let mut segs = Vec::new();
    for first in (0..gt.len()).step_by(10) {
        for &len in &SEGMENT_LENGTHS {
            if let Some(last) = (first..gt.len()).find(|&i| dist[i] > dist[first] + len) {
                segs.push((first, last, len));
            }
        }
    }
    segs
}

/// Rotation errors are angles through `acos(0.5·(tr − 1))`, as the devkit computes them;
/// its precision floor (~1.5e-8 rad for a trace rounding of 1e-16) makes an exact zero
/// read as up to ~1e-6 deg or deg/100 m.
const ACOS_FLOOR_DEG: f64 = 1e-5;

fn assert_zero_errors(r: &OdometryReport, tol: f64) {
    let e_t = r.e_t_percent.unwrap_or(0.0);
    let e_r = r.e_r_deg_per_100m.unwrap_or(0.0);
    assert!(e_t.abs() < tol, "e_t {e_t}");
    assert!(e_r.abs() < ACOS_FLOOR_DEG, "e_r {e_r}");
    assert!(r.ate_m.abs() < tol, "ate {}", r.ate_m);
    assert!(r.rpe_trans_m.abs() < tol, "rpe_t {}", r.rpe_trans_m);
    assert!(
        r.rpe_rot_deg.abs() < ACOS_FLOOR_DEG,
        "rpe_r {}",
        r.rpe_rot_deg
    );
}

#[test]
fn straight_line_with_constant_scale_error() {
    let n = 1000;
    let s = 1.1;
    let gt = straight_line(n);
    let pred: Vec<Pose> = gt
        .iter()
        .map(|p| Pose::from_translation([0.0, 0.0, p.translation[2] * s]))
        .collect();
    let r = evaluate_odometry(&gt, &pred, Alignment::None).unwrap();

    // Frames 1 m apart: the segment of length L starting at f ends at f + L + 1 (the first
    // frame strictly farther than L), covering L + 1 m, so t_err / L = |1 − s| (L + 1) / L.
    let mut sum = 0.0;
    let mut count = 0;
    for len in (1..=8).map(|k| 100 * k) {
        let mut len_count = 0;
        for first in (0..n).step_by(10) {
            if first + len + 1 < n {
                sum += (s - 1.0) * (len + 1) as f64 / len as f64;
                len_count += 1;
            }
        }
        let per = r
            .segments_by_length
            .iter()
            .find(|l| l.length_m == len as f64)
            .unwrap();
        assert_eq!(per.num_segments, len_count);
        assert_close!(
            per.e_t_percent.unwrap(),
            (s - 1.0) * (len + 1) as f64 / len as f64 * 100.0,
            1e-12
        );
        count += len_count;
    }
    assert_eq!(r.num_segments, count);
    assert_close!(r.e_t_percent.unwrap(), sum / count as f64 * 100.0, 1e-12);
    assert!(r.e_r_deg_per_100m.unwrap().abs() < 1e-12);
    // ATE: |1 − s| · sqrt(mean k²); RPE: each 1 m step is off by |1 − s|.
    let mean_k2 = (0..n).map(|k| (k * k) as f64).sum::<f64>() / n as f64;
    assert_close!(r.ate_m, (s - 1.0) * mean_k2.sqrt(), 1e-12);
    assert_close!(r.rpe_trans_m, s - 1.0, 1e-12);
    assert!(r.rpe_rot_deg.abs() < 1e-12);
    assert_eq!(r.scale, 1.0);

    // Scale alignment finds 1 / s and removes every error.
    let r = evaluate_odometry(&gt, &pred, Alignment::Scale).unwrap();
    assert_close!(r.scale, 1.0 / s, 1e-14);
    assert_zero_errors(&r, 1e-10);
}

#[test]
fn known_rotation_drift_gives_known_e_r() {
    // Positions exact, but frame k's camera is yawed by k·α: every segment from f to
    // f + L + 1 has a rotation error of exactly (L + 1)·α.
    let n = 900;
    let alpha = 1e-4;
    let gt = straight_line(n);
    let pred: Vec<Pose> = gt
        .iter()
        .enumerate()
        .map(|(k, p)| Pose::new(axis_angle([0.0, 1.0, 0.0], k as f64 * alpha), p.translation))
        .collect();
    let r = evaluate_odometry(&gt, &pred, Alignment::None).unwrap();
    let segs = devkit_segments(&gt);
    let want = segs
        .iter()
        .map(|&(f, l, len)| (l - f) as f64 * alpha / len)
        .sum::<f64>()
        / segs.len() as f64;
    assert_close!(
        r.e_r_deg_per_100m.unwrap(),
        want.to_degrees() * 100.0,
        1e-10
    );
    for per in &r.segments_by_length {
        let len = per.length_m;
        assert_close!(
            per.e_r_deg_per_100m.unwrap(),
            ((len + 1.0) * alpha / len).to_degrees() * 100.0,
            1e-10
        );
    }
    // RPE: consecutive frames differ by exactly α.
    assert_close!(r.rpe_rot_deg, alpha.to_degrees(), 1e-7);
    assert!(r.ate_m.abs() < 1e-12);
}

#[test]
fn a_global_rigid_motion_of_the_prediction_vanishes_on_rebasing() {
    let gt = curvy(400);
    let sim = Similarity {
        rotation: axis_angle([0.2, 1.0, -0.4], 1.3),
        translation: [10.0, -3.0, 7.5],
        scale: 1.0,
    };
    let pred = similarity_of(&gt, &sim);
    let r = evaluate_odometry(&gt, &pred, Alignment::None).unwrap();
    assert!(r.num_segments > 0);
    assert_zero_errors(&r, 1e-9);
}

#[test]
fn umeyama_recovers_a_known_similarity_exactly() {
    let mut rng = Rng(7);
    let src: Vec<Vec3> = (0..50)
        .map(|_| {
            [
                rng.next_f64() * 10.0,
                rng.next_f64() * 3.0,
                rng.next_f64() * 20.0,
            ]
        })
        .collect();
    let truth = Similarity {
        rotation: axis_angle([0.3, -0.5, 0.8], 2.1),
        translation: [4.0, -1.0, 0.25],
        scale: 0.37,
    };
    let dst: Vec<Vec3> = src.iter().map(|x| truth.apply(x)).collect();
    let fit = umeyama(&src, &dst, true).unwrap();
    assert_close!(fit.scale, truth.scale, 1e-13);
    for r in 0..3 {
        for c in 0..3 {
            assert!((fit.rotation[r][c] - truth.rotation[r][c]).abs() < 1e-13);
        }
        assert!((fit.translation[r] - truth.translation[r]).abs() < 1e-12);
    }
    // Without scale on a rigid motion.
    let rigid = Similarity {
        scale: 1.0,
        ..truth
    };
    let dst: Vec<Vec3> = src.iter().map(|x| rigid.apply(x)).collect();
    let fit = umeyama(&src, &dst, false).unwrap();
    assert_eq!(fit.scale, 1.0);
    for r in 0..3 {
        for c in 0..3 {
            assert!((fit.rotation[r][c] - rigid.rotation[r][c]).abs() < 1e-13);
        }
        assert!((fit.translation[r] - rigid.translation[r]).abs() < 1e-12);
    }
    // Planar points (rank-2 covariance, as a flat drive gives) still recover it exactly.
    let planar: Vec<Vec3> = src.iter().map(|p| [p[0], 0.0, p[2]]).collect();
    let dst: Vec<Vec3> = planar.iter().map(|x| truth.apply(x)).collect();
    let fit = umeyama(&planar, &dst, true).unwrap();
    assert_close!(fit.scale, truth.scale, 1e-12);
    for r in 0..3 {
        for c in 0..3 {
            assert!((fit.rotation[r][c] - truth.rotation[r][c]).abs() < 1e-12);
        }
    }
    // A mirrored target gets a proper rotation (det +1), not the reflection.
    let mirrored: Vec<Vec3> = src.iter().map(|p| [-p[0], p[1], p[2]]).collect();
    let fit = umeyama(&src, &mirrored, true).unwrap();
    let d = Pose::new(fit.rotation, [0.0; 3]);
    let det = d.rotation[0][0]
        * (d.rotation[1][1] * d.rotation[2][2] - d.rotation[1][2] * d.rotation[2][1])
        - d.rotation[0][1]
            * (d.rotation[1][0] * d.rotation[2][2] - d.rotation[1][2] * d.rotation[2][0])
        + d.rotation[0][2]
            * (d.rotation[1][0] * d.rotation[2][1] - d.rotation[1][1] * d.rotation[2][0]);
    assert_close!(det, 1.0, 1e-12);
}

#[test]
fn alignment_modes_on_a_scaled_similarity() {
    // pred = a similarity of gt with scale s. Re-basing leaves pred = gt with translations
    // times s (rotations equal). Then, with g_k the re-based gt positions:
    //   none:  t_err = |1 − s|·|chord| per segment, e_r = 0, ATE = |1 − s|·rms|g_k|
    //   scale: scale 1/s, no error
    //   6dof:  R = I, t = (1 − s)·mean(g), ATE = |1 − s|·rms|g_k − mean g|
    //   7dof:  scale 1/s, R = I, no error
    let gt = curvy(1000);
    let s = 1.25;
    let sim = Similarity {
        rotation: axis_angle([1.0, 1.0, 0.0], 0.6),
        translation: [-2.0, 5.0, 1.0],
        scale: s,
    };
    let pred = similarity_of(&gt, &sim);
    let g: Vec<Vec3> = gt
        .iter()
        .map(|p| gt[0].relative_to(p).translation)
        .collect();
    let n = g.len() as f64;
    let norm2 = |v: Vec3| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];

    let none = evaluate_odometry(&gt, &pred, Alignment::None).unwrap();
    let segs = devkit_segments(&gt);
    let want_t = segs
        .iter()
        .map(|&(f, l, len)| (s - 1.0) * gt[f].relative_to(&gt[l]).translation_norm() / len)
        .sum::<f64>()
        / segs.len() as f64;
    assert_eq!(none.num_segments, segs.len());
    assert_close!(none.e_t_percent.unwrap(), want_t * 100.0, 1e-10);
    assert!(none.e_r_deg_per_100m.unwrap() < ACOS_FLOOR_DEG);
    let rms_g = (g.iter().map(|v| norm2(*v)).sum::<f64>() / n).sqrt();
    assert_close!(none.ate_m, (s - 1.0) * rms_g, 1e-10);

    let scale = evaluate_odometry(&gt, &pred, Alignment::Scale).unwrap();
    assert_close!(scale.scale, 1.0 / s, 1e-12);
    assert_zero_errors(&scale, 1e-9);

    let six = evaluate_odometry(&gt, &pred, Alignment::SixDof).unwrap();
    assert_eq!(six.scale, 1.0);
    let mean: Vec3 = std::array::from_fn(|i| g.iter().map(|v| v[i]).sum::<f64>() / n);
    for r in 0..3 {
        for c in 0..3 {
            assert!((six.similarity.rotation[r][c] - IDENTITY3[r][c]).abs() < 1e-10);
        }
        assert_close!(six.similarity.translation[r], (1.0 - s) * mean[r], 1e-10);
    }
    let rms_c = (g
        .iter()
        .map(|v| norm2(std::array::from_fn(|i| v[i] - mean[i])))
        .sum::<f64>()
        / n)
        .sqrt();
    assert_close!(six.ate_m, (s - 1.0) * rms_c, 1e-10);

    let seven = evaluate_odometry(&gt, &pred, Alignment::SevenDof).unwrap();
    assert_eq!(seven.alignment, Alignment::default());
    assert_close!(seven.scale, 1.0 / s, 1e-12);
    assert_zero_errors(&seven, 1e-9);
    assert!(seven.format_table().contains("7dof"));
}

#[test]
fn snippet_ate_on_a_three_frame_toy_case() {
    // gt positions (0,0,0) (0,0,1) (0,0,2); pred (0,0,0) (0,0,2) (1,0,4); identity rotations.
    // Snippet 0 (frames 0..3): s = 10/21, Σ err² = 5/21, ATE = sqrt(5/21) / 3.
    // Snippet 1 (frames 1..3, relative to frame 1): gt (0,0,1), pred (1,0,2): s = 2/5,
    //   err = (0.4, 0, −0.2), ATE = sqrt(0.2) / 2.
    let gt: Vec<Pose> = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]
        .map(Pose::from_translation)
        .to_vec();
    let pred: Vec<Pose> = [[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 4.0]]
        .map(Pose::from_translation)
        .to_vec();
    let (a, b) = ((5.0f64 / 21.0).sqrt() / 3.0, 0.2f64.sqrt() / 2.0);
    let r = snippet_ate(&gt, &pred, 5).unwrap();
    assert_eq!(r.num_snippets, 2);
    assert_close!(r.mean, (a + b) / 2.0, 1e-15);
    assert_close!(r.std, (a - b).abs() / 2.0, 1e-15);
    let (ate, scale) = snippet::compute_ate(
        &[[0.0; 3], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]],
        &[[0.0; 3], [0.0, 0.0, 2.0], [1.0, 0.0, 4.0]],
    );
    assert_close!(ate, a, 1e-15);
    assert_close!(scale, 10.0 / 21.0, 1e-15);
    // With pure translations Monodepth2's chaining of local poses gives the same snippets.
    let chained = snippet::snippet_ate_chained(
        &snippet::monodepth2_local_poses(&gt),
        &snippet::monodepth2_local_poses(&pred),
        5,
    )
    .unwrap();
    assert_close!(chained.mean, r.mean, 1e-15);
    assert_close!(chained.std, r.std, 1e-15);
    // A prediction with no motion: any scale fits equally; the error is sqrt(Σ|g|²) / N.
    let still = vec![Pose::IDENTITY; 3];
    let r = snippet_ate(&gt, &still, 5).unwrap();
    assert_close!(r.mean, (5.0f64.sqrt() / 3.0 + 1.0 / 2.0) / 2.0, 1e-15);
    assert!(snippet_ate(&gt, &pred[..2], 5).is_err());
}

#[test]
fn pose_files_round_trip_and_report_bad_lines() {
    let dir = tempfile::tempdir().unwrap();
    let poses = curvy(30);
    let path = dir.path().join("00.txt");
    write_kitti_poses(&path, &poses).unwrap();
    assert_eq!(read_kitti_poses(&path).unwrap(), poses);

    let good = "1 0 0 0 0 1 0 0 0 0 1 0\n";
    let cases: [(&str, &str); 6] = [
        ("1 0 0 0 0 1 0 0 0 0 1\n", "expected 12 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 5\n", "found 13"),
        ("1 0 0 0 0 1 0 0 0 0 1 abc\n", "not numeric: \"abc\""),
        ("1 0 0 0 0 NaN 0 0 0 0 1 0\n", "number 6 is not finite"),
        ("1 0 0 0 0 1 0 0 0 0 1 inf\n", "not finite"),
        ("\n", "empty line"),
    ];
    for (bad, want) in cases {
        let p = dir.path().join("bad.txt");
        std::fs::write(&p, format!("{good}{good}{bad}{good}")).unwrap();
        let err = read_kitti_poses(&p).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, OdometryError::Parse { line: 3, .. }), "{msg}");
        assert!(msg.contains("bad.txt:3:") && msg.contains(want), "{msg}");
    }
    // Trailing blank lines are fine.
    let p = dir.path().join("trailing.txt");
    std::fs::write(&p, format!("{good}{good}\n  \n")).unwrap();
    assert_eq!(read_kitti_poses(&p).unwrap().len(), 2);
    // Empty and missing files.
    let p = dir.path().join("empty.txt");
    std::fs::write(&p, " \n\n").unwrap();
    let err = read_kitti_poses(&p).unwrap_err();
    assert!(
        matches!(err, OdometryError::EmptyFile { .. }) && err.to_string().contains("empty.txt"),
        "{err}"
    );
    let err = read_kitti_poses(dir.path().join("missing.txt")).unwrap_err();
    assert!(err.to_string().contains("missing.txt"), "{err}");
    // Mismatched lengths and too few frames.
    let err = evaluate_odometry(&poses, &poses[..29], Alignment::SevenDof).unwrap_err();
    assert!(
        matches!(err, OdometryError::LengthMismatch { gt: 30, pred: 29 }),
        "{err}"
    );
    assert!(err.to_string().contains("30") && err.to_string().contains("29"));
    assert!(matches!(
        evaluate_odometry(&poses[..1], &poses[..1], Alignment::None),
        Err(OdometryError::TooFewFrames { .. })
    ));
    let mut nan = poses.clone();
    nan[4].translation[1] = f64::NAN;
    assert!(matches!(
        evaluate_odometry(&poses, &nan, Alignment::None),
        Err(OdometryError::NonFinite { index: 4, .. })
    ));
    // A short trajectory has no segment: e_t / e_r are None, the rest is computed.
    let r = evaluate_odometry(&poses, &drift(&poses, 3), Alignment::SevenDof).unwrap();
    assert_eq!(r.num_segments, 0);
    assert!(r.e_t_percent.is_none() && r.ate_m > 0.0);
    assert!(r.format_table().contains("n/a"));
    assert!(serde_json::to_string(&r)
        .unwrap()
        .contains("\"alignment\":\"7dof\""));
}

fn real_poses(seq: &str) -> Option<Vec<Pose>> {
    let path = PathBuf::from(POSES_DIR).join(format!("{seq}.txt"));
    if !Path::new(&path).exists() {
        println!(
            "skipped: {} is absent (KITTI odometry ground-truth poses)",
            path.display()
        );
        return None;
    }
    Some(read_kitti_poses(&path).unwrap())
}

#[test]
fn real_kitti_09_and_10() {
    for (seq, frames) in [("09", 1591), ("10", 1201)] {
        let Some(gt) = real_poses(seq) else { return };
        assert_eq!(gt.len(), frames);
        for align in [
            Alignment::None,
            Alignment::Scale,
            Alignment::SixDof,
            Alignment::SevenDof,
        ] {
            let r = evaluate_odometry(&gt, &gt, align).unwrap();
            assert!(r.num_segments > 400, "{seq}: {} segments", r.num_segments);
            assert_zero_errors(&r, 1e-9);
            assert!(r.snippet_ate.mean < 1e-12);
            assert_close!(r.scale, 1.0, 1e-12);
        }

        // A global similarity: 7-DoF (and scale) alignment removes it exactly, none does not.
        let s = 0.8;
        let sim = Similarity {
            rotation: axis_angle([0.1, 1.0, 0.3], 0.9),
            translation: [120.0, -4.0, 33.0],
            scale: s,
        };
        let pred = similarity_of(&gt, &sim);
        let seven = evaluate_odometry(&gt, &pred, Alignment::SevenDof).unwrap();
        assert_close!(seven.scale, 1.0 / s, 1e-12);
        assert_zero_errors(&seven, 1e-8);
        let none = evaluate_odometry(&gt, &pred, Alignment::None).unwrap();
        assert!(
            none.e_t_percent.unwrap() > 15.0 && none.e_r_deg_per_100m.unwrap() < ACOS_FLOOR_DEG,
            "{seq}: {}",
            none.format_table()
        );

        // Drift, then a global similarity: the 7-DoF numbers equal those of the drift alone.
        let drifted = drift(&gt, 42);
        let base = evaluate_odometry(&gt, &drifted, Alignment::SevenDof).unwrap();
        let moved =
            evaluate_odometry(&gt, &similarity_of(&drifted, &sim), Alignment::SevenDof).unwrap();
        assert!(base.e_t_percent.unwrap() > 0.1 && base.e_r_deg_per_100m.unwrap() > 0.01);
        assert_close!(moved.scale * s, base.scale, 1e-9);
        assert_close!(moved.e_t_percent.unwrap(), base.e_t_percent.unwrap(), 1e-9);
        assert_close!(
            moved.e_r_deg_per_100m.unwrap(),
            base.e_r_deg_per_100m.unwrap(),
            1e-9
        );
        assert_close!(moved.ate_m, base.ate_m, 1e-9);
        assert_close!(moved.rpe_trans_m, base.rpe_trans_m, 1e-9);
        assert_close!(moved.rpe_rot_deg, base.rpe_rot_deg, 1e-9);
        assert_close!(moved.snippet_ate.mean, base.snippet_ate.mean, 1e-9);
        for (a, b) in moved
            .segments_by_length
            .iter()
            .zip(&base.segments_by_length)
        {
            assert_eq!(a.num_segments, b.num_segments);
            assert_close!(a.e_t_percent.unwrap(), b.e_t_percent.unwrap(), 1e-9);
        }
        // 7-DoF can only do better than 6-DoF on ATE (it has one more degree of freedom).
        let six = evaluate_odometry(&gt, &drifted, Alignment::SixDof).unwrap();
        assert!(base.ate_m <= six.ate_m + 1e-12);
        println!(
            "sequence {seq}, drifted prediction:\n{}",
            base.format_table()
        );
    }
}
