//! KITTI odometry metrics as the standard toolkit computes them: the KITTI devkit's
//! `evaluate_odometry.cpp` segment errors, with the alignment, ATE and RPE that
//! kitti-odom-eval (Huangying-Zhan) adds around them, and the 5-frame snippet ATE of
//! SfMLearner / Monodepth2.
//!
//! [`evaluate_odometry`] follows kitti-odom-eval's `KittiEvalOdom.eval` for one sequence:
//!
//! 1. both trajectories are re-based to their first frame (`P_0⁻¹ P_k`);
//! 2. the prediction is aligned to the ground truth on positions ([`Alignment`]):
//!    `scale` multiplies its translations by `Σ p·g / Σ p·p`; `6dof`/`7dof` fit Umeyama
//!    (`g ≈ c R p + t`, `c = 1` for 6dof) and replace every pose by `[R | t] · [R_k | c t_k]`
//!    (so the rotations turn too);
//! 3. segment errors ([`sequence_errors`]): every 10th frame starts segments of 100, 200, …,
//!    800 m of ground-truth path; `e_t` and `e_r` are the means over all segments of
//!    `t_err / len` and `r_err / len`, reported as % and deg/100 m;
//! 4. ATE: RMSE of the aligned positions, metres; RPE: means over consecutive frames of the
//!    relative-motion error's translation (m) and angle (deg).
//!
//! The report also carries the snippet ATE ([`snippet`]), computed on the trajectories as
//! given (it is invariant to re-basing and fits its own scale per snippet).

mod align;
mod io;
mod kitti;
mod pose;
pub mod snippet;

use std::fmt::Write as _;
use std::path::PathBuf;

use serde::Serialize;

pub use align::{scale_lse, svd3, umeyama, Alignment, Similarity};
pub use io::{format_kitti_poses, parse_kitti_poses, read_kitti_poses, write_kitti_poses};
pub use kitti::{
    ate_rmse, last_frame_from_segment_length, rpe, sequence_errors, trajectory_distances,
    SegmentError, SEGMENT_LENGTHS, STEP_SIZE,
};
pub use pose::{axis_angle, rotation_angle, Mat3, Pose, Vec3, IDENTITY3};
pub use snippet::{snippet_ate, SnippetAte, MONODEPTH2_TRACK_LENGTH};

/// Why a trajectory could not be read or evaluated.
#[derive(Debug, thiserror::Error)]
pub enum OdometryError {
    #[error("cannot read or write {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{} holds no poses", path.display())]
    EmptyFile { path: PathBuf },
    #[error("the ground truth has {gt} poses but the prediction has {pred}: they must match frame for frame")]
    LengthMismatch { gt: usize, pred: usize },
    #[error("{frames} poses given, at least {needed} needed")]
    TooFewFrames { frames: usize, needed: usize },
    #[error("{which} pose {index} has a non-finite entry")]
    NonFinite { which: &'static str, index: usize },
    #[error("degenerate input: {0}")]
    Degenerate(String),
}

/// Checks equal lengths, a minimum count and finite entries.
fn check_pair(gt: &[Pose], pred: &[Pose], needed: usize) -> Result<(), OdometryError> {
    if gt.len() != pred.len() {
        return Err(OdometryError::LengthMismatch {
            gt: gt.len(),
            pred: pred.len(),
        });
    }
    if gt.len() < needed {
        return Err(OdometryError::TooFewFrames {
            frames: gt.len(),
            needed,
        });
    }
    for (which, traj) in [("ground-truth", gt), ("predicted", pred)] {
        if let Some(index) = traj.iter().position(|p| !p.is_finite()) {
            return Err(OdometryError::NonFinite { which, index });
        }
    }
    Ok(())
}

/// Every pose expressed relative to the first: `P_0⁻¹ P_k`.
pub fn rebase_to_first(poses: &[Pose]) -> Vec<Pose> {
    let Some(first) = poses.first() else {
        return Vec::new();
    };
    let inv = first.inverse();
    poses.iter().map(|p| inv.compose(p)).collect()
}

/// Fits the alignment of `pred` to `gt` on positions (both already re-based).
pub fn fit_alignment(
    gt: &[Pose],
    pred: &[Pose],
    align: Alignment,
) -> Result<Similarity, OdometryError> {
    let g: Vec<Vec3> = gt.iter().map(|p| p.translation).collect();
    let p: Vec<Vec3> = pred.iter().map(|p| p.translation).collect();
    match align {
        Alignment::None => Ok(Similarity::IDENTITY),
        Alignment::Scale => Ok(Similarity {
            scale: scale_lse(&p, &g)?,
            ..Similarity::IDENTITY
        }),
        Alignment::SixDof => umeyama(&p, &g, false),
        Alignment::SevenDof => umeyama(&p, &g, true),
    }
}

/// Applies a fitted alignment as kitti-odom-eval does: `[R | t] · [R_k | c t_k]`.
pub fn apply_alignment(pred: &[Pose], sim: &Similarity) -> Vec<Pose> {
    let rigid = Pose::new(sim.rotation, sim.translation);
    pred.iter()
        .map(|p| {
            let scaled = Pose::new(p.rotation, pose::scale(p.translation, sim.scale));
            rigid.compose(&scaled)
        })
        .collect()
}

/// Mean errors of the segments of one nominal length.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LengthErrors {
    pub length_m: f64,
    pub num_segments: usize,
    /// `None` when the trajectory has no segment this long.
    pub e_t_percent: Option<f64>,
    pub e_r_deg_per_100m: Option<f64>,
}

/// One sequence's odometry metrics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OdometryReport {
    pub alignment: Alignment,
    /// The fitted alignment of the (re-based) prediction to the (re-based) ground truth.
    pub similarity: Similarity,
    /// The scale applied to the prediction's translations (`similarity.scale`).
    pub scale: f64,
    pub num_frames: usize,
    pub num_segments: usize,
    /// Mean over all segments of `t_err / len`, in %. `None` when the ground-truth path is
    /// no longer than 100 m (kitti-odom-eval prints 0 there).
    pub e_t_percent: Option<f64>,
    /// Mean over all segments of `r_err / len`, in degrees per 100 m.
    pub e_r_deg_per_100m: Option<f64>,
    pub ate_m: f64,
    pub rpe_trans_m: f64,
    pub rpe_rot_deg: f64,
    pub segments_by_length: Vec<LengthErrors>,
    /// Monodepth2's 5-frame snippet ATE on the inputs as given.
    pub snippet_ate: SnippetAte,
}

fn mean_errors(errs: &[&SegmentError]) -> (Option<f64>, Option<f64>) {
    if errs.is_empty() {
        return (None, None);
    }
    let n = errs.len() as f64;
    let t = errs.iter().map(|e| e.t_err).sum::<f64>() / n;
    let r = errs.iter().map(|e| e.r_err).sum::<f64>() / n;
    (Some(t * 100.0), Some(r.to_degrees() * 100.0))
}

/// The KITTI odometry metrics of `pred` against `gt` (absolute camera-to-world poses, one
/// per frame, same frames), with kitti-odom-eval's re-basing and `align` (see the module
/// docs). Needs at least 2 frames.
pub fn evaluate_odometry(
    gt: &[Pose],
    pred: &[Pose],
    align: Alignment,
) -> Result<OdometryReport, OdometryError> {
    check_pair(gt, pred, 2)?;
    let gt_r = rebase_to_first(gt);
    let pred_r = rebase_to_first(pred);
    let similarity = fit_alignment(&gt_r, &pred_r, align)?;
    let aligned = apply_alignment(&pred_r, &similarity);

    let errs = sequence_errors(&gt_r, &aligned);
    let all: Vec<&SegmentError> = errs.iter().collect();
    let (e_t_percent, e_r_deg_per_100m) = mean_errors(&all);
    let segments_by_length = SEGMENT_LENGTHS
        .iter()
        .map(|&len| {
            let these: Vec<&SegmentError> = errs.iter().filter(|e| e.length == len).collect();
            let (t, r) = mean_errors(&these);
            LengthErrors {
                length_m: len,
                num_segments: these.len(),
                e_t_percent: t,
                e_r_deg_per_100m: r,
            }
        })
        .collect();
    let (rpe_t, rpe_r) = rpe(&gt_r, &aligned);
    Ok(OdometryReport {
        alignment: align,
        similarity,
        scale: similarity.scale,
        num_frames: gt.len(),
        num_segments: errs.len(),
        e_t_percent,
        e_r_deg_per_100m,
        ate_m: ate_rmse(&gt_r, &aligned),
        rpe_trans_m: rpe_t,
        rpe_rot_deg: rpe_r.to_degrees(),
        segments_by_length,
        snippet_ate: snippet_ate(gt, pred, MONODEPTH2_TRACK_LENGTH)?,
    })
}

fn opt(v: Option<f64>, width: usize, prec: usize) -> String {
    match v {
        Some(v) => format!("{v:>width$.prec$}"),
        None => format!("{:>width$}", "n/a"),
    }
}

impl OdometryReport {
    /// A plain-text table for the CLI.
    pub fn format_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "KITTI odometry: {} frames, {} segments, alignment {} (scale {:.6})",
            self.num_frames, self.num_segments, self.alignment, self.scale
        );
        let rows = [
            ("Translational error (%)", opt(self.e_t_percent, 12, 4)),
            (
                "Rotational error (deg/100m)",
                opt(self.e_r_deg_per_100m, 12, 4),
            ),
            ("ATE (m)", format!("{:>12.4}", self.ate_m)),
            ("RPE (m)", format!("{:>12.4}", self.rpe_trans_m)),
            ("RPE (deg)", format!("{:>12.4}", self.rpe_rot_deg)),
            (
                "Snippet ATE, 5 frames (m)",
                format!(
                    "{:>12.4} ± {:.4} ({} snippets)",
                    self.snippet_ate.mean, self.snippet_ate.std, self.snippet_ate.num_snippets
                ),
            ),
        ];
        for (name, value) in rows {
            let _ = writeln!(s, "  {name:<28}{value}");
        }
        let _ = writeln!(
            s,
            "  {:>10} {:>9} {:>12} {:>16}",
            "length (m)", "segments", "e_t (%)", "e_r (deg/100m)"
        );
        for l in &self.segments_by_length {
            let _ = writeln!(
                s,
                "  {:>10.0} {:>9} {} {}",
                l.length_m,
                l.num_segments,
                opt(l.e_t_percent, 12, 4),
                opt(l.e_r_deg_per_100m, 16, 4)
            );
        }
        s
    }
}
