//! The trained module: DepthNet, one PoseNet and (with `model.depth = manydepth`) ManyDepth's
//! multi-frame student, built from the `[model]` section.

use std::path::Path;

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Device, Tensor, TensorData};
use scipad_geometry::pose::transformation_from_parameters;
use scipad_model::depth_net::{DepthNet, DepthNetConfig, ScaledDisparity};
use scipad_model::manydepth::{LookupFrame, ManyDepthInput, ManyDepthNet, ManyDepthNetConfig};
use scipad_model::pose_baseline::{BaselinePoseNet, BaselinePoseNetConfig};
use scipad_model::pose_scipad::{
    Frame0Features, ScipadPoseInput, ScipadPoseNet, ScipadPoseNetConfig, SourceFrame,
    TableVAblation,
};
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

/// Which network predicts depth when a model is evaluated or run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DepthBranch {
    /// The multi-frame student when the model has one (what SCIPaD, ManyDepth and TriDepth
    /// report), else the single-frame DepthNet.
    #[default]
    Student,
    /// The single-frame DepthNet (the teacher of the multi-frame framework).
    Teacher,
}

/// What a depth prediction of frame 0 reads: the frame and, for the multi-frame student,
/// the previous frame and the intrinsics at the frame's size.
#[derive(Debug, Clone)]
pub struct DepthQuery {
    /// Frame 0, `[B, 3, H, W]` in [0, 1].
    pub frame0: Tensor<4>,
    /// Frame −1 per sample, `[B, 3, H, W]`; `None` when no sample has one.
    pub previous: Option<Tensor<4>>,
    /// The samples whose frame −1 does not exist (the first frame of a sequence); their
    /// slot of `previous` may hold anything of the right size (frame 0, say). The student
    /// sees the empty cost volume its zero-pose augmentation trains it for: a zero pose.
    pub no_previous: Vec<bool>,
    /// `[B, 4, 4]` at `H × W`.
    pub k: Tensor<3>,
    /// `[B, 4, 4]`.
    pub inv_k: Tensor<3>,
}

fn model_err(e: &dyn std::fmt::Display) -> TrainError {
    TrainError::Model(e.to_string())
}

impl ScipadModel {
    /// Whether depth comes from the multi-frame student under `branch`.
    pub fn uses_student(&self, branch: DepthBranch) -> bool {
        self.multi.is_some() && branch == DepthBranch::Student
    }

    /// Frame 0 → `source` transform (`[B, 4, 4]`, the warp's `T`) from the PoseNet, for a
    /// source at `offset` (negative: the pair is inverted, as Monodepth2 does). `depth0`
    /// and `inv_k` feed the SCIPaD PoseNet; `frame0_features` are its frozen branch's
    /// features of frame 0 when already computed.
    ///
    /// # Errors
    /// A model error (shapes).
    pub fn source_transform(
        &self,
        frame0: Tensor<4>,
        source: Tensor<4>,
        offset: i32,
        depth0: Tensor<4>,
        inv_k: Tensor<3>,
        frame0_features: Option<&Frame0Features>,
    ) -> Result<Tensor<3>> {
        let b = frame0.dims()[0];
        let (pose, invert) = match &self.pose {
            PoseNet::Baseline(net) => {
                let pose = if offset < 0 {
                    net.forward_pair(source, frame0)
                } else {
                    net.forward_pair(frame0, source)
                }
                .map_err(|e| model_err(&e))?;
                (pose, offset < 0)
            }
            PoseNet::Scipad(net) => {
                let out = net
                    .forward_with(
                        ScipadPoseInput {
                            frame0,
                            source,
                            source_frame: if offset < 0 {
                                SourceFrame::Previous
                            } else {
                                SourceFrame::Next
                            },
                            depth0,
                            inv_k,
                        },
                        frame0_features,
                    )
                    .map_err(|e| model_err(&e))?;
                (out.pose, out.invert)
            }
        };
        Ok(transformation_from_parameters(
            pose.axisangle.reshape([b, 3]),
            pose.translation.reshape([b, 3]),
            invert,
        ))
    }

    /// The single-frame DepthNet's scale-0 depth of `frame` `[B, 3, H, W]`, for inference
    /// (use a validation copy); see [`run_queued`].
    ///
    /// # Errors
    /// A frame size the network cannot take.
    pub fn single_frame_depth(&self, frame: Tensor<4>) -> Result<ScaledDisparity> {
        let disp = self.depth.forward(frame).map_err(|e| model_err(&e))?.disp[0].clone();
        Ok(self.depth.depth(run_queued(disp)?))
    }

    /// Frame 0's scale-0 depth from `branch`: the DepthNet alone, or (the student) the
    /// DepthNet's depth → the PoseNet's pose of frame −1 → the cost volume over frame −1
    /// at the checkpoint's adaptive depth range → the multi-frame network, as ManyDepth's
    /// `evaluate_depth.py` runs it. Use a validation copy (`model.valid()`).
    ///
    /// # Errors
    /// A model error (shapes, an invalid depth range).
    pub fn predict_depth(&self, query: DepthQuery, branch: DepthBranch) -> Result<ScaledDisparity> {
        let DepthQuery {
            frame0,
            previous,
            no_previous,
            k,
            inv_k,
        } = query;
        let teacher = self.single_frame_depth(frame0.clone())?;
        let Some(multi) = self.multi.as_ref().filter(|_| self.uses_student(branch)) else {
            return Ok(teacher);
        };
        let lookup = match previous {
            Some(previous) => {
                let pose = self.source_transform(
                    frame0.clone(),
                    previous.clone(),
                    -1,
                    teacher.depth,
                    inv_k.clone(),
                    None,
                )?;
                let pose = if no_previous.iter().any(|&m| m) {
                    let keep: Vec<f32> = no_previous
                        .iter()
                        .map(|&m| if m { 0.0 } else { 1.0 })
                        .collect();
                    let b = keep.len();
                    let keep =
                        Tensor::<3>::from_data(TensorData::new(keep, [b, 1, 1]), &k.device());
                    pose * keep
                } else {
                    pose
                };
                LookupFrame {
                    image: previous,
                    pose,
                }
            }
            None => LookupFrame {
                image: frame0.clone(),
                pose: k.zeros_like(),
            },
        };
        let range = multi.depth_bin_tracker();
        let out = multi
            .forward(ManyDepthInput {
                image: frame0,
                lookups: vec![lookup],
                k,
                inv_k,
                min_depth_bin: range.min_depth,
                max_depth_bin: range.max_depth,
            })
            .map_err(|e| model_err(&e))?;
        Ok(multi.depth(run_queued(out.disp[0].clone())?))
    }
}

/// Runs the operations queued on `disp`'s device before the disparity → depth conversion.
///
/// burn 0.22's fusion (cuda, wgpu, and the cpu JIT) computes that conversion wrongly when it
/// is fused into the network's still-pending inference kernels: relative errors of ~10^2 and
/// negative depths, reproduced on `--features cpu` by `tests/fused_cpu_backend.rs`. Inference
/// only: one sync per batch.
fn run_queued(disp: Tensor<4>) -> Result<Tensor<4>> {
    disp.device()
        .sync()
        .map_err(|e| TrainError::Model(format!("running the depth network: {e:?}")))?;
    Ok(disp)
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

/// `into` with `from`'s weights, byte for byte, wherever each lives (`from` on a GPU and `into`
/// on the CPU, say). Everything else about `into` (its device, its BatchNorm mode) stays.
///
/// # Errors
/// [`TrainError::Model`] if the weights do not serialise or do not fit `into`.
pub fn copy_weights(from: &ScipadModel, into: ScipadModel) -> Result<ScipadModel> {
    let bytes = from
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| TrainError::Model(format!("serialising the weights: {e:?}")))?;
    let record = ModuleRecord::from_bytes(bytes)
        .map_err(|e| TrainError::Model(format!("reading the weights back: {e:?}")))?;
    into.try_load_record(record)
        .map_err(|e| TrainError::Model(format!("the weights do not fit the model: {e:?}")))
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
