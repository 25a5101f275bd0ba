//! The 5-frame snippet ATE of SfMLearner and Monodepth2 (`evaluate_pose.py`), quirks kept.
//!
//! Monodepth2 evaluates its pose network on KITTI odometry 09/10 like this: for every start
//! `i in range(0, num_frames - 1)` it chains up to `track_length - 1 = 4` frame-to-frame
//! poses starting at `i` into a snippet of positions (`dump_xyz`, first position the
//! origin), once for the prediction and once for the ground truth, and scores the pair with
//! `compute_ate`:
//!
//! ```text
//! offset = gt[0] − pred[0];  pred += offset           (a no-op here: both start at 0)
//! scale  = Σ gt·pred / Σ pred²                          (uncentred least squares)
//! rmse   = sqrt(Σ |scale·pred − gt|²) / N               (divided by N, not sqrt(N): a quirk)
//! ```
//!
//! The reported numbers are `np.mean` and `np.std` (population, ddof 0) over the snippets.
//! The snippets near the end are shorter (the last one has two positions), and there are
//! `num_frames − 1` of them.
//!
//! Two entry points:
//!
//! - [`snippet_ate`] takes absolute trajectories. The snippet starting at frame `i` holds
//!   frames `i .. min(i + track_length, n)`, and its positions are those of
//!   `P_i⁻¹ · P_j`: each frame's position expressed in the frame of the snippet's first
//!   camera. This is what the snippet means geometrically, and what chaining the true
//!   frame-to-frame motions `P_{k−1}⁻¹ P_k` gives.
//! - [`snippet_ate_chained`] takes frame-to-frame poses in Monodepth2's convention and
//!   chains them exactly as `dump_xyz` does. Monodepth2's ground-truth locals are
//!   `L_k = (G_{k−1}⁻¹ G_k)⁻¹` (the transform from frame `k−1` to frame `k`, the same
//!   convention as its PoseNet output), and `dump_xyz` multiplies them left to right,
//!   `L_{i+1} L_{i+2} …`, which is not `G_i⁻¹ G_j` unless the rotations commute (pure
//!   translation, or one fixed axis). [`monodepth2_local_poses`] builds those `L_k` from an
//!   absolute trajectory, so `snippet_ate_chained(&monodepth2_local_poses(gt),
//!   &monodepth2_local_poses(pred), 5)` is the number Monodepth2 would print for a PoseNet
//!   whose outputs were those of `pred`.
//!
//! One deviation: where a predicted snippet has no motion at all (`Σ pred² = 0`), numpy's
//! `0/0` makes the scale NaN and poisons the mean; any scale gives the same error there
//! (the prediction is all zeros), so this uses scale 0 and reports `sqrt(Σ |gt|²) / N`.

use serde::{Deserialize, Serialize};

use super::pose::{dot, sub, Pose, Vec3};
use super::OdometryError;

/// Monodepth2's `track_length`.
pub const MONODEPTH2_TRACK_LENGTH: usize = 5;

/// Mean and population standard deviation of the snippet ATEs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SnippetAte {
    pub mean: f64,
    pub std: f64,
    pub num_snippets: usize,
    pub track_length: usize,
}

/// SfMLearner's `compute_ate(gtruth_xyz, pred_xyz)`: returns `(rmse, scale)`.
pub fn compute_ate(gt: &[Vec3], pred: &[Vec3]) -> (f64, f64) {
    let n = gt.len().min(pred.len());
    if n == 0 {
        return (0.0, 0.0);
    }
    let offset = sub(gt[0], pred[0]);
    let shifted: Vec<Vec3> = pred[..n]
        .iter()
        .map(|p| [p[0] + offset[0], p[1] + offset[1], p[2] + offset[2]])
        .collect();
    let (mut num, mut den) = (0.0, 0.0);
    for (g, p) in gt.iter().zip(&shifted) {
        num += dot(g, p);
        den += dot(p, p);
    }
    let scale = if den > 0.0 { num / den } else { 0.0 };
    let se: f64 = gt
        .iter()
        .zip(&shifted)
        .map(|(g, p)| {
            let e = [
                p[0] * scale - g[0],
                p[1] * scale - g[1],
                p[2] * scale - g[2],
            ];
            dot(&e, &e)
        })
        .sum();
    (se.sqrt() / n as f64, scale)
}

fn mean_std(values: &[f64], track_length: usize) -> SnippetAte {
    let n = values.len();
    if n == 0 {
        return SnippetAte {
            mean: 0.0,
            std: 0.0,
            num_snippets: 0,
            track_length,
        };
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
    SnippetAte {
        mean,
        std: var.sqrt(),
        num_snippets: n,
        track_length,
    }
}

/// The snippet ATE from absolute trajectories (see the module docs): snippets start at
/// every frame `0 .. n − 1` and hold `min(track_length, n − i)` frames, positions taken
/// relative to the snippet's first camera (`P_i⁻¹ P_j`).
pub fn snippet_ate(
    gt: &[Pose],
    pred: &[Pose],
    track_length: usize,
) -> Result<SnippetAte, OdometryError> {
    super::check_pair(gt, pred, 2)?;
    if track_length < 2 {
        return Err(OdometryError::Degenerate(format!(
            "track_length must be at least 2, got {track_length}"
        )));
    }
    let n = gt.len();
    let local = |traj: &[Pose], i: usize| -> Vec<Vec3> {
        let end = (i + track_length).min(n);
        let inv = traj[i].inverse();
        traj[i..end]
            .iter()
            .map(|p| inv.compose(p).translation)
            .collect()
    };
    let ates: Vec<f64> = (0..n - 1)
        .map(|i| compute_ate(&local(gt, i), &local(pred, i)).0)
        .collect();
    Ok(mean_std(&ates, track_length))
}

/// Monodepth2's frame-to-frame ground-truth poses from an absolute trajectory:
/// `L_k = (G_{k−1}⁻¹ G_k)⁻¹` for `k = 1 .. n` (`n − 1` poses).
pub fn monodepth2_local_poses(absolute: &[Pose]) -> Vec<Pose> {
    absolute
        .windows(2)
        .map(|w| w[0].relative_to(&w[1]).inverse())
        .collect()
}

/// SfMLearner's `dump_xyz`: positions of the running product `I · L_0 · L_1 · …`.
pub fn dump_xyz(locals: &[Pose]) -> Vec<Vec3> {
    let mut xyz = Vec::with_capacity(locals.len() + 1);
    let mut cam_to_world = Pose::IDENTITY;
    xyz.push(cam_to_world.translation);
    for l in locals {
        cam_to_world = cam_to_world.compose(l);
        xyz.push(cam_to_world.translation);
    }
    xyz
}

/// Monodepth2's loop verbatim in meaning: `gt_local` and `pred_local` are the `n − 1`
/// frame-to-frame poses; for `i in 0 .. n − 1` the snippets are
/// `dump_xyz(local[i .. i + track_length − 1])`.
pub fn snippet_ate_chained(
    gt_local: &[Pose],
    pred_local: &[Pose],
    track_length: usize,
) -> Result<SnippetAte, OdometryError> {
    super::check_pair(gt_local, pred_local, 1)?;
    if track_length < 2 {
        return Err(OdometryError::Degenerate(format!(
            "track_length must be at least 2, got {track_length}"
        )));
    }
    let m = gt_local.len();
    let ates: Vec<f64> = (0..m)
        .map(|i| {
            let end = (i + track_length - 1).min(m);
            compute_ate(&dump_xyz(&gt_local[i..end]), &dump_xyz(&pred_local[i..end])).0
        })
        .collect();
    Ok(mean_std(&ates, track_length))
}
