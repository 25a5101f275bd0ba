//! Checks a GPU backend against the CPU before an evaluation trusts its numbers.
//!
//! burn's kernel fusion on CUDA has open bugs that return wrong values without any error
//! (tracel-ai/burn#5122: a fused forward with a narrow `[N, 1]` output; #4366: fused inference
//! diverging), and on an H200 our DepthNet's validation forward returned negative depth maps
//! (BENCHMARKS.md, session 13). So before a checkpoint is scored on `wgpu` or `cuda`, the same
//! checkpoint predicts the scale-0 disparity and the relative pose of a fixed test pair on that
//! backend and on flex; if they disagree beyond [`TOLERANCE`], the evaluation stops with the
//! measured errors instead of reporting metrics from wrong predictions.
//!
//! The tolerance is meant for gross failures, not rounding: CUDA's tensor-core kernels may read
//! f32 as TF32 (10-bit mantissa, about 1e-3 relative per operation). What the check measures
//! on a real GPU is not recorded yet, so the 5 % limit is a judgement, not a measurement.

use std::path::Path;

use burn::tensor::Device;
use scipad_data::dataset::NormalisedIntrinsics;
use scipad_data::decode::Rgb8Image;
use scipad_data::snippet::scaled_k;
use scipad_eval::odometry::Pose;

use crate::config::BackendKind;
use crate::evaluate::{depth_query, frames_tensor, relative_poses, scaled_disparities};
use crate::evaluate::{EvalError, Result};
use crate::model::{DepthBranch, ScipadModel};
use crate::probe::load_checkpoint;

/// The largest relative error accepted on either output.
pub const TOLERANCE: f64 = 0.05;

/// How far one backend's predictions are from the reference's on the test pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Disagreement {
    /// `‖a − b‖₂ / ‖a‖₂` of the scaled disparity map.
    pub disparity: f64,
    /// `‖t_a − t_b‖₂ / (‖t_a‖₂ + 1e-3)` of the translation (the `1e-3` keeps an untrained
    /// PoseNet's near-zero translation from turning rounding into a large ratio).
    pub translation: f64,
    /// `‖R_a − R_b‖_F` (rotations have unit scale).
    pub rotation: f64,
}

impl Disagreement {
    /// The largest of the three errors.
    pub fn worst(&self) -> f64 {
        self.disparity.max(self.translation).max(self.rotation)
    }
}

/// The backends whose kernels are fused and generated at run time: the ones checked.
pub fn needs_check(backend: BackendKind) -> bool {
    matches!(
        backend,
        BackendKind::Cuda | BackendKind::Wgpu | BackendKind::Cpu
    )
}

/// A deterministic test pair at `width × height`: smooth texture plus a fine pattern, the
/// second frame shifted 2 px to the left (a small forward motion for the PoseNet to see).
pub fn test_pair(width: u32, height: u32) -> (Rgb8Image, Rgb8Image) {
    let frame = |shift: f32| {
        let mut data = Vec::with_capacity((width * height * 3) as usize);
        for y in 0..height {
            for x in 0..width {
                let (u, v) = (x as f32 + shift, y as f32);
                for c in 0..3 {
                    let phase = c as f32 * 2.1;
                    let value = 0.5
                        + 0.3 * (u * 0.05 + phase).sin() * (v * 0.07).cos()
                        + 0.15 * ((u * 0.31 + v * 0.17 + phase).sin());
                    data.push((value.clamp(0.0, 1.0) * 255.0).round() as u8);
                }
            }
        }
        Rgb8Image {
            width,
            height,
            data,
        }
    };
    (frame(0.0), frame(2.0))
}

/// The scaled disparity and the relative pose `branch` of `model` predicts for the test pair.
fn predict(
    model: &ScipadModel,
    device: &Device,
    branch: DepthBranch,
    (width, height): (u32, u32),
) -> Result<(Vec<f32>, Pose)> {
    let (first, second) = test_pair(width, height);
    let k = scaled_k(&NormalisedIntrinsics::MONODEPTH2, width, height, false);
    // Frame 0 is `second`; its previous frame (the student's lookup) is `first`.
    let query = depth_query(&[&second], &[Some(&first)], &[k], device)?;
    let disparity = scaled_disparities(model, query, branch)?
        .into_iter()
        .next()
        .ok_or_else(|| EvalError::Invalid("internal: no disparity for the test pair".into()))?
        .data;
    let pose = relative_poses(
        model,
        frames_tensor(&[&first], device),
        frames_tensor(&[&second], device),
        &k,
    )?
    .into_iter()
    .next()
    .ok_or_else(|| EvalError::Invalid("internal: no pose for the test pair".into()))?;
    Ok((disparity, pose))
}

fn l2(values: impl Iterator<Item = f64>) -> f64 {
    values.map(|v| v * v).sum::<f64>().sqrt()
}

/// How far `model` on `device` is from `reference` on `reference_device` (the same weights)
/// on the test pair at `size = (width, height)`.
///
/// # Errors
/// A model error on either backend.
pub fn compare(
    reference: (&ScipadModel, &Device),
    model: (&ScipadModel, &Device),
    branch: DepthBranch,
    size: (u32, u32),
) -> Result<Disagreement> {
    let (da, pa) = predict(reference.0, reference.1, branch, size)?;
    let (db, pb) = predict(model.0, model.1, branch, size)?;
    let disparity = l2(da.iter().zip(&db).map(|(&a, &b)| a as f64 - b as f64))
        / l2(da.iter().map(|&a| a as f64)).max(f64::MIN_POSITIVE);
    let translation = l2((0..3).map(|i| pa.translation[i] - pb.translation[i]))
        / (l2(pa.translation.iter().copied()) + 1e-3);
    let rotation = l2((0..9).map(|i| pa.rotation[i / 3][i % 3] - pb.rotation[i / 3][i % 3]));
    // A NaN anywhere must fail the check, and NaN compares false with everything.
    let nan_to_inf = |v: f64| if v.is_nan() { f64::INFINITY } else { v };
    Ok(Disagreement {
        disparity: nan_to_inf(disparity),
        translation: nan_to_inf(translation),
        rotation: nan_to_inf(rotation),
    })
}

/// The error an evaluation stops with when `found` exceeds [`TOLERANCE`].
pub fn judge(backend: BackendKind, checkpoint: &Path, found: &Disagreement) -> Result<()> {
    if found.worst() <= TOLERANCE {
        return Ok(());
    }
    Err(EvalError::Mismatch(format!(
        "{}: the {} backend disagrees with the CPU (flex) on the same weights: scale-0 \
         disparity off by {:.2e}, translation by {:.2e}, rotation by {:.2e} (relative; more \
         than {TOLERANCE} is a wrong result, not rounding). Its metrics would be wrong, so \
         nothing was scored. Evaluate with `--backend flex`; see BENCHMARKS.md on burn's \
         fusion bugs",
        checkpoint.display(),
        backend.name(),
        found.disparity,
        found.translation,
        found.rotation,
    )))
}

/// Loads `checkpoint` again on flex and checks `model` (the same checkpoint on `backend`)
/// against it; nothing is done for the CPU backends. Returns what was measured.
///
/// # Errors
/// The disagreement (see [`judge`]); an unreadable checkpoint; a model error.
pub fn check_checkpoint(
    checkpoint: &Path,
    backend: BackendKind,
    model: &ScipadModel,
    device: &Device,
    branch: DepthBranch,
    size: (u32, u32),
) -> Result<Option<Disagreement>> {
    if !needs_check(backend) {
        return Ok(None);
    }
    let cpu = Device::flex();
    let (_, reference) = load_checkpoint(checkpoint, &cpu)?;
    let found = compare((&reference, &cpu), (model, device), branch, size)?;
    tracing::info!(
        backend = backend.name(),
        disparity = found.disparity,
        translation = found.translation,
        rotation = found.rotation,
        "backend checked against the CPU"
    );
    judge(backend, checkpoint, &found)?;
    Ok(Some(found))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{build_model, copy_weights};
    use crate::TrainConfig;

    fn tiny(device: &Device) -> (ScipadModel, (u32, u32)) {
        let config = TrainConfig::load(
            None,
            &[
                "model.size=\"tiny\"".into(),
                "data.height=64".into(),
                "data.width=160".into(),
            ],
        )
        .unwrap();
        let (model, _) = build_model(&config.model, device).unwrap();
        (model, (config.data.width, config.data.height))
    }

    #[test]
    fn the_same_weights_on_two_cpu_backends_agree() {
        let flex = Device::flex();
        let ndarray = crate::backend::open_device(BackendKind::Ndarray).unwrap();
        let (model, size) = tiny(&flex);
        let other = copy_weights(&model, tiny(&ndarray).0).unwrap();
        let found = compare(
            (&model, &flex),
            (&other, &ndarray),
            DepthBranch::Student,
            size,
        )
        .unwrap();
        assert!(found.worst() < 1e-4, "{found:?}");
        judge(BackendKind::Cuda, Path::new("ck"), &found).unwrap();
    }

    #[test]
    fn different_weights_are_caught_and_the_error_names_the_checkpoint_and_backend() {
        let flex = Device::flex();
        let (model, size) = tiny(&flex);
        // Other random weights stand in for a backend computing something else.
        let (other, _) = tiny(&flex);
        let found = compare((&model, &flex), (&other, &flex), DepthBranch::Student, size).unwrap();
        assert!(found.worst() > TOLERANCE, "{found:?}");
        let message = judge(BackendKind::Cuda, Path::new("runs/a/checkpoints/7"), &found)
            .unwrap_err()
            .to_string();
        assert!(message.contains("runs/a/checkpoints/7"), "{message}");
        assert!(message.contains("the cuda backend disagrees"), "{message}");
        assert!(message.contains("--backend flex"), "{message}");
    }

    #[test]
    fn non_finite_errors_fail_and_only_fused_backends_are_checked() {
        let found = Disagreement {
            disparity: f64::INFINITY,
            translation: 0.0,
            rotation: 0.0,
        };
        assert!(judge(BackendKind::Wgpu, Path::new("ck"), &found).is_err());
        assert!(needs_check(BackendKind::Cuda) && needs_check(BackendKind::Wgpu));
        assert!(!needs_check(BackendKind::Flex) && !needs_check(BackendKind::Ndarray));
    }
}
