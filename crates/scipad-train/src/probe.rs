//! Depth predictions and their errors against ground-truth depth PNGs in the KITTI layout
//! (`<drive>/proj_depth/groundtruth/image_0{2,3}/<frame>.png`, uint16 = 256 · metres, as KITTI's
//! annotated depth and our synthetic set store them).
//!
//! This is the quick check a training run needs (the overfit test, the learning benchmark);
//! the evaluation service adds the full Eigen protocol.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::Device;
use scipad_data::depth_png::read_depth_png;
use scipad_data::snippet::Sample;
use scipad_eval::depth::{evaluate_depth_map, mean_errors, DepthErrors};

use crate::checkpoint::{read_store_checkpoint, StepChoice, CONFIG_PART, MODEL_PART};
use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::evaluate::depth_query;
use crate::model::{build_model, DepthBranch, DepthQuery, ScipadModel};

/// Depth in metres of frame 0 of each sample, `[H · W]` per sample, from the un-augmented
/// frames and `branch`: the multi-frame student, when the model has one, matches frame 0
/// against the sample's frame −1 (an empty cost volume when it has none). `model` should be
/// a validation copy (`model.valid()`).
pub fn predict_depth(
    model: &ScipadModel,
    samples: &[Sample],
    device: &Device,
    branch: DepthBranch,
) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        let depth = model.predict_depth(sample_query(s, device)?, branch)?.depth;
        out.push(depth.into_data().iter::<f32>().collect());
    }
    Ok(out)
}

/// A one-sample [`DepthQuery`] from a sample's un-augmented frames 0 and −1 (if present).
///
/// # Errors
/// Singular intrinsics.
pub fn sample_query(s: &Sample, device: &Device) -> Result<DepthQuery> {
    let at = |offset: i32| s.offsets.iter().position(|&o| o == offset);
    depth_query(
        &[&s.frames[at(0).unwrap_or(0)]],
        &[at(-1).map(|i| &s.frames[i])],
        &[s.k],
        device,
    )
    .map_err(|e| TrainError::Batch(format!("{}: {e}", s.id)))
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

/// Median-scaled depth errors (Monodepth2's protocol, no crop) of `model`'s `branch` on un-augmented,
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
    branch: DepthBranch,
) -> Result<DepthErrors> {
    let preds = predict_depth(model, samples, device, branch)?;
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

/// Loads a checkpoint folder on local disk (a local store's
/// `runs/<run>/checkpoints/<step>/`, or any folder with `config.toml` and `model.bpk`): its
/// configuration and the model with its weights, on `device`. When the folder has a
/// `manifest.json`, every part is first verified against it (size and SHA-256).
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the file that is missing, unreadable or corrupt.
pub fn load_checkpoint(dir: &Path, device: &Device) -> Result<(TrainConfig, ScipadModel)> {
    let fail = |path: PathBuf, message: String| TrainError::Checkpoint { path, message };
    crate::checkpoint::verify_folder(dir)?;
    let config_path = dir.join(CONFIG_PART);
    let text = std::fs::read_to_string(&config_path)
        .map_err(|e| fail(config_path.clone(), e.to_string()))?;
    let weights_path = dir.join(MODEL_PART);
    let bytes =
        std::fs::read(&weights_path).map_err(|e| fail(weights_path.clone(), e.to_string()))?;
    model_from_parts(
        &text,
        bytes,
        &dir.display().to_string(),
        weights_path,
        device,
    )
}

/// Loads checkpoint `step` (or the newest that verifies) of `run` from the store at `url`,
/// verified against its manifest: its URL, configuration and model on `device`.
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the checkpoint or part; store errors.
pub fn load_store_checkpoint(
    url: &str,
    options: &scipad_store::StoreOptions,
    run: &str,
    step: &StepChoice,
    device: &Device,
) -> Result<(String, TrainConfig, ScipadModel)> {
    let (location, _, parts) = read_store_checkpoint(url, options, run, step)?;
    let get = |name: &str| {
        parts.get(name).ok_or_else(|| TrainError::Checkpoint {
            path: PathBuf::from(&location),
            message: format!("has no part `{name}`"),
        })
    };
    let text =
        String::from_utf8(get(CONFIG_PART)?.to_vec()).map_err(|_| TrainError::Checkpoint {
            path: PathBuf::from(format!("{location}/{CONFIG_PART}")),
            message: "not UTF-8".into(),
        })?;
    let model = get(MODEL_PART)?.to_vec();
    let (config, model) = model_from_parts(
        &text,
        model,
        &location,
        PathBuf::from(format!("{location}/{MODEL_PART}")),
        device,
    )?;
    Ok((location, config, model))
}

fn model_from_parts(
    config_text: &str,
    weights: Vec<u8>,
    origin: &str,
    weights_path: PathBuf,
    device: &Device,
) -> Result<(TrainConfig, ScipadModel)> {
    let fail = |path: PathBuf, message: String| TrainError::Checkpoint { path, message };
    let config = TrainConfig::from_toml_str(config_text, &format!("{origin}/{CONFIG_PART}"))?;
    let mut model_config = config.model.clone();
    // The checkpoint holds every weight: do not read the ImageNet files again.
    model_config.resnet18_weights.clear();
    model_config.resnet50_weights.clear();
    let (model, _) = build_model(&model_config, device)?;
    let record = ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(weights))
        .map_err(|e| fail(weights_path.clone(), format!("{e:?}")))?;
    let model = model
        .try_load_record(record)
        .map_err(|e| fail(weights_path, format!("{e:?}")))?;
    Ok((config, model))
}
