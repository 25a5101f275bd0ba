//! Depth predictions and their errors against ground-truth depth PNGs in the KITTI layout
//! (`<drive>/proj_depth/groundtruth/image_0{2,3}/<frame>.png`, uint16 = 256 · metres, as KITTI's
//! annotated depth and our synthetic set store them).
//!
//! This is the quick check a training run needs (the overfit test, the learning benchmark);
//! the evaluation service adds the full Eigen protocol.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Device, Tensor, TensorData};
use scipad_data::depth_png::read_depth_png;
use scipad_data::snippet::Sample;
use scipad_eval::depth::{evaluate_depth_map, mean_errors, DepthErrors};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::model::{build_model, ScipadModel};

/// Depth in metres of frame 0 of each sample, `[H · W]` per sample, from the un-augmented
/// frames. `model` should be a validation copy (`model.valid()`).
pub fn predict_depth(
    model: &ScipadModel,
    samples: &[Sample],
    device: &Device,
) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        let t = s.offsets.iter().position(|&o| o == 0).unwrap_or(0);
        let (h, w) = s.size();
        let image = Tensor::<4>::from_data(
            TensorData::new(s.frames[t].to_chw_f32(), [1, 3, h as usize, w as usize]),
            device,
        );
        let disp = model
            .depth
            .forward(image)
            .map_err(|e| TrainError::Model(e.to_string()))?
            .disp;
        let depth = model.depth.depth(disp[0].clone()).depth;
        out.push(depth.into_data().iter::<f32>().collect());
    }
    Ok(out)
}

/// The ground-truth PNG of a snippet id `"<date>/<drive> <frame> <l|r>"` under `root`.
pub fn ground_truth_path(root: &Path, id: &str) -> Option<PathBuf> {
    let mut parts = id.split_whitespace();
    let (folder, frame, side) = (
        parts.next()?,
        parts.next()?.parse::<u64>().ok()?,
        parts.next()?,
    );
    let cam = if side == "r" { "image_03" } else { "image_02" };
    Some(
        root.join(folder)
            .join("proj_depth")
            .join("groundtruth")
            .join(cam)
            .join(format!("{frame:010}.png")),
    )
}

/// Median-scaled depth errors (Monodepth2's protocol, no crop) of `model` on un-augmented,
/// un-flipped `samples`, against the ground truth under `root`. The ground truth must have
/// the training size.
///
/// # Errors
/// A missing or unreadable ground-truth file (named), a size mismatch.
pub fn depth_errors(
    model: &ScipadModel,
    samples: &[Sample],
    root: &Path,
    device: &Device,
) -> Result<DepthErrors> {
    let preds = predict_depth(model, samples, device)?;
    let mut per_image = Vec::new();
    for (s, pred) in samples.iter().zip(&preds) {
        let path = ground_truth_path(root, &s.id).ok_or_else(|| {
            TrainError::Batch(format!(
                "snippet id `{}` is not `<date>/<drive> <frame> <side>`",
                s.id
            ))
        })?;
        let gt = read_depth_png(&path)?;
        let (e, _) = evaluate_depth_map(pred, &gt.data, None, true)
            .map_err(|e| TrainError::Batch(format!("{}: {e}", path.display())))?;
        per_image.push(e);
    }
    Ok(mean_errors(&per_image))
}

/// Loads a checkpoint folder written by [`crate::trainer::Trainer::save_checkpoint`]: its
/// configuration and the model with its weights, on `device`.
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the file that is missing or unreadable.
pub fn load_checkpoint(dir: &Path, device: &Device) -> Result<(TrainConfig, ScipadModel)> {
    let fail = |path: PathBuf, message: String| TrainError::Checkpoint { path, message };
    let config_path = dir.join("config.toml");
    let text = std::fs::read_to_string(&config_path)
        .map_err(|e| fail(config_path.clone(), e.to_string()))?;
    let config = TrainConfig::from_toml_str(&text, &config_path.display().to_string())?;
    let mut model_config = config.model.clone();
    // The checkpoint holds every weight: do not read the ImageNet files again.
    model_config.resnet18_weights.clear();
    model_config.resnet50_weights.clear();
    let (model, _) = build_model(&model_config, device)?;
    let weights_path = dir.join("model.bpk");
    let bytes =
        std::fs::read(&weights_path).map_err(|e| fail(weights_path.clone(), e.to_string()))?;
    let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| fail(weights_path.clone(), format!("{e:?}")))?;
    let model = model
        .try_load_record(record)
        .map_err(|e| fail(weights_path, format!("{e:?}")))?;
    Ok((config, model))
}
