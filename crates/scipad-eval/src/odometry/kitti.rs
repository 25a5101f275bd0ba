//! The KITTI devkit's segment errors (`evaluate_odometry.cpp`) and kitti-odom-eval's ATE and
//! RPE, on trajectories that are already re-based and aligned.

use serde::{Deserialize, Serialize};

use super::pose::{norm, sub, Pose};

/// The devkit's segment lengths, metres.
pub const SEGMENT_LENGTHS: [f64; 8] = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0];
/// The devkit's spacing of segment starts, frames.
pub const STEP_SIZE: usize = 10;

/// One segment's errors, as the devkit's `errors` struct holds them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SegmentError {
    pub first_frame: usize,
    /// The first frame farther than `length` along the ground-truth path.
    pub last_frame: usize,
    /// The nominal segment length, metres.
    pub length: f64,
    /// Rotation error over the segment divided by `length`, radians per metre.
    pub r_err: f64,
    /// Translation error over the segment divided by `length` (a fraction, not %).
    pub t_err: f64,
    /// `length / (0.1 · (last − first + 1))`, m/s at KITTI's 10 Hz.
    pub speed: f64,
}

/// The devkit's `trajectoryDistances`: cumulative path length along the positions.
pub fn trajectory_distances(poses: &[Pose]) -> Vec<f64> {
    let mut dist = Vec::with_capacity(poses.len());
    let mut acc = 0.0;
    for (i, p) in poses.iter().enumerate() {
        if i > 0 {
            acc += norm(&sub(poses[i - 1].translation, p.translation));
        }
        dist.push(acc);
    }
    dist
}

/// The devkit's `lastFrameFromSegmentLength`: the first frame `i ≥ first_frame` with
/// `dist[i] > dist[first_frame] + length`.
pub fn last_frame_from_segment_length(
    dist: &[f64],
    first_frame: usize,
    length: f64,
) -> Option<usize> {
    (first_frame..dist.len()).find(|&i| dist[i] > dist[first_frame] + length)
}

/// The devkit's `calcSequenceErrors`: for every `first_frame` in `0, 10, 20, …` and every
/// length in 100..800 m that still fits, `pose_error = (pred_first⁻¹ pred_last)⁻¹ ·
/// (gt_first⁻¹ gt_last)`, `r_err = angle(pose_error) / len`, `t_err = |t(pose_error)| / len`.
/// Distances come from the ground truth. `gt` and `pred` must have the same length.
pub fn sequence_errors(gt: &[Pose], pred: &[Pose]) -> Vec<SegmentError> {
    let n = gt.len().min(pred.len());
    let dist = trajectory_distances(&gt[..n]);
    let mut errs = Vec::new();
    for first_frame in (0..n).step_by(STEP_SIZE) {
        for &length in &SEGMENT_LENGTHS {
            let Some(last_frame) = last_frame_from_segment_length(&dist, first_frame, length)
            else {
                continue;
            };
            let delta_gt = gt[first_frame].relative_to(&gt[last_frame]);
            let delta_pred = pred[first_frame].relative_to(&pred[last_frame]);
            let pose_error = delta_pred.relative_to(&delta_gt);
            let num_frames = (last_frame - first_frame + 1) as f64;
            errs.push(SegmentError {
                first_frame,
                last_frame,
                length,
                r_err: pose_error.rotation_angle() / length,
                t_err: pose_error.translation_norm() / length,
                speed: length / (0.1 * num_frames),
            });
        }
    }
    errs
}

/// kitti-odom-eval's `compute_ATE`: RMSE of the position differences, metres.
pub fn ate_rmse(gt: &[Pose], pred: &[Pose]) -> f64 {
    let n = gt.len().min(pred.len());
    if n == 0 {
        return 0.0;
    }
    let se: f64 = gt
        .iter()
        .zip(pred)
        .map(|(g, p)| {
            let d = sub(g.translation, p.translation);
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        })
        .sum();
    (se / n as f64).sqrt()
}

/// kitti-odom-eval's `compute_RPE`: over consecutive frames,
/// `E = (gt_i⁻¹ gt_{i+1})⁻¹ (pred_i⁻¹ pred_{i+1})`; the means (not RMSE) of `|t(E)|`
/// (metres) and `angle(E)` (radians).
pub fn rpe(gt: &[Pose], pred: &[Pose]) -> (f64, f64) {
    let n = gt.len().min(pred.len());
    if n < 2 {
        return (0.0, 0.0);
    }
    let (mut t, mut r) = (0.0, 0.0);
    for i in 0..n - 1 {
        let gt_rel = gt[i].relative_to(&gt[i + 1]);
        let pred_rel = pred[i].relative_to(&pred[i + 1]);
        let e = gt_rel.relative_to(&pred_rel);
        t += e.translation_norm();
        r += e.rotation_angle();
    }
    let m = (n - 1) as f64;
    (t / m, r / m)
}
