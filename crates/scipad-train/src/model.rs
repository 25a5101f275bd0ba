//! The trained module: DepthNet, one PoseNet and (with `model.depth = manydepth`) ManyDepth's
//! multi-frame student, built from the `[model]` section.

use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use scipad_model::depth_net::{DepthNet, DepthNetConfig};
use scipad_model::manydepth::{ManyDepthNet, ManyDepthNetConfig};
use scipad_model::pose_baseline::{BaselinePoseNet, BaselinePoseNetConfig};
use scipad_model::pose_scipad::{ScipadPoseNet, ScipadPoseNetConfig, TableVAblation};
use scipad_model::pretrained::load_resnet_weights;
use scipad_model::resnet::ModelSize;

use crate::config::{DepthNetKind, ModelConfig, PoseNetKind, SizeConfig};
use crate::error::{Result, TrainError};

/// The pose network being trained.
#[derive(Module, Debug)]
pub enum PoseNet {
    /// The paper's PoseNet (semantic branch, CAFFE feature flow, PCA, HPEI).
    Scipad(ScipadPoseNet),
    /// Monodepth2's separate ResNet-18 PoseNet (the baseline of Table IV).
    Baseline(BaselinePoseNet),
}

/// Everything one optimiser updates: DepthNet, the PoseNet and, in the multi-frame
/// framework, the student (whose adaptive depth-bin range is a running state inside it,
/// so checkpoints carry it).
#[derive(Module, Debug)]
pub struct ScipadModel {
    /// The single-frame DepthNet (the teacher when `multi` is present).
    pub depth: DepthNet,
    pub pose: PoseNet,
    /// ManyDepth's multi-frame student (`model.depth = manydepth`).
    pub multi: Option<ManyDepthNet>,
}

impl ModelConfig {
    /// The size preset of `scipad-model`.
    pub fn model_size(&self) -> ModelSize {
        match self.size {
            SizeConfig::Full => ModelSize::Full,
            SizeConfig::Tiny => ModelSize::Tiny,
        }
    }

    /// The SCIPaD PoseNet configuration this section describes.
    pub fn scipad_pose_config(&self) -> Result<ScipadPoseNetConfig> {
        let mut config = ScipadPoseNetConfig::new()
            .with_size(self.model_size())
            .with_unfrozen_flow_backbone(self.unfrozen_flow_backbone);
        if self.ablation != "none" {
            let ablation =
                TableVAblation::parse(&self.ablation).map_err(|e| TrainError::ConfigValue {
                    key: "model.ablation".into(),
                    message: e.to_string(),
                })?;
            config = ablation.apply(config);
        }
        Ok(config)
    }
}

/// Builds the networks on `device` (seed the device first for reproducible weights) and
/// loads the ImageNet weights the section names. Returns the model and one line per file
/// loaded.
pub fn build_model(config: &ModelConfig, device: &Device) -> Result<(ScipadModel, Vec<String>)> {
    let size = config.model_size();
    let mut depth = DepthNetConfig::new()
        .with_size(size)
        .with_min_depth(config.min_depth)
        .with_max_depth(config.max_depth)
        .init(device);
    let mut pose = match config.pose_net {
        PoseNetKind::Scipad => PoseNet::Scipad(
            config
                .scipad_pose_config()?
                .init(device)
                .map_err(|e| TrainError::Model(e.to_string()))?,
        ),
        PoseNetKind::Baseline => {
            PoseNet::Baseline(BaselinePoseNetConfig::new().with_size(size).init(device))
        }
    };

    let mut multi = match config.depth {
        DepthNetKind::Single => None,
        DepthNetKind::Manydepth => Some(
            ManyDepthNetConfig::new()
                .with_size(size)
                .with_min_depth(config.min_depth)
                .with_max_depth(config.max_depth)
                .init(device)
                .map_err(|e| TrainError::Model(e.to_string()))?,
        ),
    };

    let mut loaded = Vec::new();
    let pretrained_err =
        |e: scipad_model::pretrained::PretrainedError| TrainError::Model(e.to_string());
    if !config.resnet18_weights.is_empty() {
        let path = Path::new(&config.resnet18_weights);
        loaded.push(format!(
            "depth encoder: {}",
            load_resnet_weights(&mut depth.encoder, path).map_err(pretrained_err)?
        ));
        let pose_encoder = match &mut pose {
            PoseNet::Scipad(net) => net.semantic.as_mut(),
            PoseNet::Baseline(net) => Some(&mut net.encoder),
        };
        if let Some(encoder) = pose_encoder {
            loaded.push(format!(
                "pose encoder: {}",
                load_resnet_weights(encoder, path).map_err(pretrained_err)?
            ));
        }
        if let Some(net) = &mut multi {
            loaded.push(format!(
                "multi-frame encoder: {}",
                load_resnet_weights(&mut net.encoder, path).map_err(pretrained_err)?
            ));
        }
    }
    if !config.resnet50_weights.is_empty() {
        let PoseNet::Scipad(net) = &mut pose else {
            return Err(TrainError::ConfigValue {
                key: "model.resnet50_weights".into(),
                message: "only the SCIPaD PoseNet has a ResNet-50 (feature-flow) branch".into(),
            });
        };
        let Some(frozen) = net.frozen.take() else {
            return Err(TrainError::ConfigValue {
                key: "model.resnet50_weights".into(),
                message: format!(
                    "the ablation `{}` has no feature-flow branch",
                    config.ablation
                ),
            });
        };
        let (frozen, report) = frozen
            .with_resnet_weights(Path::new(&config.resnet50_weights))
            .map_err(pretrained_err)?;
        net.frozen = Some(frozen);
        loaded.push(format!("feature-flow branch: {report}"));
    }
    Ok((ScipadModel { depth, pose, multi }, loaded))
}
