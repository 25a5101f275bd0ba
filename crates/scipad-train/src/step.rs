//! One training step: both networks, the Monodepth2 objective, gradients.
//!
//! Monodepth2's `process_batch` with `frame_ids = [0, -1, 1]`:
//! - DepthNet sees the colour-augmented target; the objective sees un-augmented frames.
//! - The baseline PoseNet sees each pair in temporal order (`[−1, 0]`, `[0, +1]`) and the
//!   transform of a preceding frame is inverted. The SCIPaD PoseNet sees frame 0, the source,
//!   DepthNet's scale-0 depth of frame 0 and `K⁻¹`, and says itself whether to invert.
//!
//! With `model.depth = manydepth` (a framework `loss.preset`), ManyDepth's `process_batch`
//! as SCIPaD's release runs it ([`TrainStep::forward_framework`]): the DepthNet is the
//! single-frame teacher, the PoseNet runs as above on the teacher's depth, and the
//! multi-frame student matches frame 0 against frame −1 warped with the (detached) pose of
//! −1, after the static-frame / zero-pose augmentation of 25 % of the samples each. The
//! adaptive depth range is then moved towards the teacher's depth.
//!
//! The step is split into [`TrainStep::gradients`] and the optimiser update (in
//! [`crate::trainer`]) so a data-parallel replica can average gradients in between.

use burn::optim::GradientsParams;
use burn::tensor::{Distribution, Tensor, TensorData};
use scipad_model::manydepth::{LookupFrame, ManyDepthInput};
use scipad_objective::framework::{
    BranchInputs, FrameworkLossConfig, FrameworkLossInputs, FrameworkLossOutput,
};
use scipad_objective::loss::{LossInputs, LossOutput, MonodepthLossConfig};
use scipad_objective::triplet::TripletLossConfig;

use crate::batch::Batch;
use crate::config::{LossPreset, TrainConfig};
use crate::error::{Result, TrainError};
use crate::model::{PoseNet, ScipadModel};

/// The scalar results of one step (read back from the device once).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct StepMetrics {
    /// The minimised objective.
    pub loss: f32,
    /// Its photometric part (mean over scales).
    pub photometric: f32,
    /// Its weighted smoothness part.
    pub smoothness: f32,
    /// Fraction of pixels auto-masked (identity reprojection won).
    pub automask_fraction: f32,
    /// Multi-frame framework: ManyDepth's consistency loss (0 otherwise).
    #[serde(default)]
    pub consistency: f32,
    /// Multi-frame framework: the weighted triplet loss (0 without labels).
    #[serde(default)]
    pub triplet: f32,
    /// Multi-frame framework: fraction of pixels the student's reprojection applies to.
    #[serde(default)]
    pub multi_frame_fraction: f32,
    /// Multi-frame framework: the mean of the student's and of the teacher's scale-0 depth
    /// (the networks' own scale, metres between `model.min_depth` and `max_depth`): a branch
    /// that collapses shows where it goes, near or far.
    #[serde(default)]
    pub student_depth_mean: f32,
    #[serde(default)]
    pub teacher_depth_mean: f32,
}

/// Share of samples whose lookup frame is replaced by the current frame (ManyDepth
/// `trainer.py:322`, SCIPaD `trainer.py:213`: `random.random() < 0.25`).
pub const STATIC_FRAME_PROBABILITY: f64 = 0.25;
/// Share of samples whose matching pose is zeroed, i.e. an empty cost volume (ManyDepth
/// `trainer.py:330`: `elif rand_num < 0.5`).
pub const ZERO_POSE_PROBABILITY: f64 = 0.25;

/// The PoseNet's transforms of one batch.
struct Poses {
    /// Offsets of the sources, in batch order.
    offsets: Vec<i32>,
    /// Un-augmented source frames (for the loss).
    sources: Vec<Tensor<4>>,
    /// Target → source transforms.
    transforms: Vec<Tensor<3>>,
}

/// The forward pass and objective of a training step.
#[derive(Debug, Clone)]
pub struct TrainStep {
    /// Monodepth2's objective (`loss.preset = monodepth2`).
    pub loss: MonodepthLossConfig,
    /// The multi-frame framework's objective (any other preset).
    pub framework: Option<FrameworkLossConfig>,
    /// ManyDepth's static-frame and zero-pose augmentations.
    pub matching_augmentation: bool,
}

fn target_index(batch: &Batch) -> Result<usize> {
    batch.offsets.iter().position(|&o| o == 0).ok_or_else(|| {
        TrainError::Batch(format!(
            "offsets {:?} have no target frame 0",
            batch.offsets
        ))
    })
}

fn model_err(e: &dyn std::fmt::Display) -> TrainError {
    TrainError::Model(e.to_string())
}

impl TrainStep {
    /// The objective configuration from the `[loss]` and `[model]` sections.
    pub fn from_config(config: &TrainConfig) -> Self {
        let l = &config.loss;
        let framework = match l.preset {
            LossPreset::Monodepth2 => None,
            LossPreset::ScipadRelease => Some(FrameworkLossConfig::scipad_release()),
            LossPreset::Manydepth => Some(FrameworkLossConfig::manydepth()),
            LossPreset::Tridepth => Some(FrameworkLossConfig::tridepth()),
        }
        .map(|f| {
            // The preset fixes the structure; the values come from the configuration (the
            // preset's layer put its own under the user's keys).
            f.with_ssim_weight(l.ssim_weight)
                .with_l1_weight(l.l1_weight)
                .with_smoothness_weight(l.smoothness_weight)
                .with_num_scales(l.num_scales)
                .with_automask(l.automask)
                .with_automask_noise(l.automask_noise)
                .with_avg_reprojection(l.avg_reprojection)
                .with_min_depth(config.model.min_depth)
                .with_max_depth(config.model.max_depth)
                .with_motion_masking(l.motion_masking)
                .with_matching_augmentation(l.matching_augmentation)
                .with_warp_align_corners(l.warp_align_corners)
                .with_use_triplet(l.triplet_weight > 0.0)
                .with_triplet(
                    TripletLossConfig::new()
                        .with_weight(l.triplet_weight)
                        .with_margin(l.triplet_margin),
                )
        });
        TrainStep {
            framework,
            matching_augmentation: l.matching_augmentation,
            loss: MonodepthLossConfig::new()
                .with_ssim_weight(l.ssim_weight)
                .with_l1_weight(l.l1_weight)
                .with_smoothness_weight(l.smoothness_weight)
                .with_num_scales(l.num_scales)
                .with_automask(l.automask)
                .with_automask_noise(l.automask_noise)
                .with_avg_reprojection(l.avg_reprojection)
                .with_min_depth(config.model.min_depth)
                .with_max_depth(config.model.max_depth)
                .with_warp_align_corners(l.warp_align_corners),
        }
    }

    /// Runs the networks and the objective.
    ///
    /// # Errors
    /// A batch without frame 0 or sources, or inputs the networks refuse.
    pub fn forward(&self, model: &ScipadModel, batch: &Batch) -> Result<LossOutput> {
        let target = target_index(batch)?;
        let depth_out = model
            .depth
            .forward(batch.frames_aug[target].clone())
            .map_err(|e| model_err(&e))?;
        let disparities: Vec<Tensor<4>> = depth_out.disp.to_vec();
        let depth0 = model.depth.depth(disparities[0].clone()).depth; // [B, 1, H, W]
        let Poses {
            sources,
            transforms,
            ..
        } = self.poses(model, batch, target, depth0)?;
        let out = self.loss.compute(LossInputs {
            target: batch.frames[target].clone(),
            target_pyramid: batch
                .target_pyramid
                .as_ref()
                .map(|p| p[..self.loss.num_scales].to_vec()),
            sources,
            disparities: disparities[..self.loss.num_scales].to_vec(),
            k: batch.k.clone(),
            inv_k: batch.inv_k.clone(),
            transforms,
        })?;
        Ok(out)
    }

    /// The PoseNet for every source of the batch (see the module docs).
    fn poses(
        &self,
        model: &ScipadModel,
        batch: &Batch,
        target: usize,
        depth0: Tensor<4>,
    ) -> Result<Poses> {
        let mut poses = Poses {
            offsets: Vec::new(),
            sources: Vec::new(),
            transforms: Vec::new(),
        };
        // Frame 0's frozen ResNet-50 features, once for every source.
        let frame0_features = match &model.pose {
            PoseNet::Scipad(net) => net
                .frame0_features(batch.frames_aug[target].clone())
                .map_err(|e| model_err(&e))?,
            PoseNet::Baseline(_) => None,
        };
        for (i, &offset) in batch.offsets.iter().enumerate() {
            if offset == 0 {
                continue;
            }
            poses.transforms.push(model.source_transform(
                batch.frames_aug[target].clone(),
                batch.frames_aug[i].clone(),
                offset,
                depth0.clone(),
                batch.inv_k.clone(),
                frame0_features.as_ref(),
            )?);
            poses.sources.push(batch.frames[i].clone());
            poses.offsets.push(offset);
        }
        if poses.sources.is_empty() {
            return Err(TrainError::Batch(format!(
                "offsets {:?} have no source frame",
                batch.offsets
            )));
        }
        Ok(poses)
    }

    /// Which samples get the static-frame and which the zero-pose augmentation, drawn from
    /// the device's generator (seeded per step by the trainer, like the auto-mask noise).
    fn draw_matching_augmentation(
        &self,
        b: usize,
        device: &burn::tensor::Device,
    ) -> (Vec<bool>, Vec<bool>) {
        if !self.matching_augmentation {
            return (vec![false; b], vec![false; b]);
        }
        let u: Vec<f32> = Tensor::<1>::random([b], Distribution::Uniform(0.0, 1.0), device)
            .into_data()
            .iter::<f32>()
            .collect();
        let stat: Vec<bool> = u
            .iter()
            .map(|&u| (u as f64) < STATIC_FRAME_PROBABILITY)
            .collect();
        let zero: Vec<bool> = u
            .iter()
            .map(|&u| {
                let u = u as f64;
                (STATIC_FRAME_PROBABILITY..STATIC_FRAME_PROBABILITY + ZERO_POSE_PROBABILITY)
                    .contains(&u)
            })
            .collect();
        (stat, zero)
    }

    /// The multi-frame framework's forward pass and objective (see the module docs).
    /// `labels` (`[B, 1, H, W]` class ids of frame 0) turn on the triplet loss.
    ///
    /// # Errors
    /// A model without the student, a batch without frame 0 or −1, or inputs the networks
    /// or the objective refuse.
    pub fn forward_framework(
        &self,
        model: &ScipadModel,
        batch: &Batch,
        labels: Option<Tensor<4>>,
    ) -> Result<FrameworkLossOutput> {
        let (Some(framework), Some(multi)) = (&self.framework, &model.multi) else {
            return Err(TrainError::Model(
                "the multi-frame step needs a framework loss.preset and model.depth = manydepth"
                    .into(),
            ));
        };
        let target = target_index(batch)?;
        let previous = batch.offsets.iter().position(|&o| o == -1).ok_or_else(|| {
            TrainError::Batch(format!(
                "offsets {:?} have no frame -1 for the multi-frame cost volume",
                batch.offsets
            ))
        })?;
        let teacher = model
            .depth
            .forward_with_features(batch.frames_aug[target].clone())
            .map_err(|e| model_err(&e))?;
        let depth0 = model.depth.depth(teacher.disp[0].clone()).depth; // [B, 1, H, W]
        let poses = self.poses(model, batch, target, depth0)?;
        let j = poses
            .offsets
            .iter()
            .position(|&o| o == -1)
            .expect("frame -1 is a source");
        let b = batch.k.dims()[0];
        let device = batch.k.device();

        // ManyDepth's matching augmentations, per sample.
        let (stat, zero) = self.draw_matching_augmentation(b, &device);
        let column = |flags: &[bool]| -> Vec<f32> {
            flags.iter().map(|&f| if f { 1.0 } else { 0.0 }).collect()
        };
        let s = Tensor::<4>::from_data(TensorData::new(column(&stat), [b, 1, 1, 1]), &device);
        let z = Tensor::<3>::from_data(TensorData::new(column(&zero), [b, 1, 1]), &device);
        // Static camera: the lookup frame is the current, un-augmented frame.
        let lookup = batch.frames_aug[previous].clone() * s.clone().neg().add_scalar(1.0)
            + batch.frames[target].clone() * s;
        // Missing frame: a zero pose empties the cost volume.
        let pose = poses.transforms[j].clone().detach() * z.neg().add_scalar(1.0);
        let tracker = multi.depth_bin_tracker();
        let student = multi
            .forward(ManyDepthInput {
                image: batch.frames_aug[target].clone(),
                lookups: vec![LookupFrame {
                    image: lookup,
                    pose,
                }],
                k: batch.k.clone(),
                inv_k: batch.inv_k.clone(),
                min_depth_bin: tracker.min_depth,
                max_depth_bin: tracker.max_depth,
            })
            .map_err(|e| model_err(&e))?;
        let augmented: Vec<bool> = stat.iter().zip(&zero).map(|(a, b)| *a || *b).collect();
        let n = framework.num_scales;
        let out = framework.compute(FrameworkLossInputs {
            target: batch.frames[target].clone(),
            target_pyramid: batch.target_pyramid.as_ref().map(|p| p[..n].to_vec()),
            sources: poses.sources,
            k: batch.k.clone(),
            inv_k: batch.inv_k.clone(),
            transforms: poses.transforms,
            teacher: BranchInputs {
                disparities: teacher.disp.to_vec(),
                features: Some(teacher.features.to_vec()),
            },
            student: BranchInputs {
                disparities: student.disp.to_vec(),
                features: Some(student.features.to_vec()),
            },
            confidence: student.cost.confidence,
            matching_depth: student.cost.matching_depth,
            augmented,
            labels,
        })?;
        Ok(out)
    }

    /// As [`Self::gradients`], with `labels` for the triplet loss of the multi-frame
    /// framework (ignored by the Monodepth2 objective).
    ///
    /// # Errors
    /// As [`Self::gradients`].
    pub fn gradients_with_labels(
        &self,
        model: &ScipadModel,
        batch: &Batch,
        labels: Option<Tensor<4>>,
        step: u64,
    ) -> Result<(GradientsParams, StepMetrics)> {
        if self.framework.is_none() {
            return self.gradients(model, batch, step);
        }
        let out = self.forward_framework(model, batch, labels)?;
        let metrics = read_framework_metrics(&out);
        if !metrics.loss.is_finite() {
            return Err(TrainError::NonFiniteLoss {
                step,
                value: metrics.loss,
                photometric: metrics.photometric,
                smoothness: metrics.smoothness,
            });
        }
        let grads = out.total.backward();
        let framework = self.framework.as_ref().expect("checked above");
        if framework.train_teacher {
            if let Some(multi) = &model.multi {
                multi.record_teacher_depth(out.teacher_depth);
            }
        }
        Ok((GradientsParams::from_grads(grads, model), metrics))
    }

    /// Forward, backward, and the gradients of every trainable parameter of `model`.
    ///
    /// # Errors
    /// As [`Self::forward`]; [`TrainError::NonFiniteLoss`] when the loss is NaN or infinite
    /// (`step` is only used in that message).
    pub fn gradients(
        &self,
        model: &ScipadModel,
        batch: &Batch,
        step: u64,
    ) -> Result<(GradientsParams, StepMetrics)> {
        if self.framework.is_some() {
            // The batch's labels (if any) turn TriDepth's triplet loss on.
            return self.gradients_with_labels(model, batch, batch.labels.clone(), step);
        }
        let out = self.forward(model, batch)?;
        let metrics = read_metrics(&out);
        if !metrics.loss.is_finite() {
            return Err(TrainError::NonFiniteLoss {
                step,
                value: metrics.loss,
                photometric: metrics.photometric,
                smoothness: metrics.smoothness,
            });
        }
        let grads = out.total.backward();
        Ok((GradientsParams::from_grads(grads, model), metrics))
    }
}

/// One-element tensors read back with a single device-to-host transfer.
fn read_scalars<const N: usize>(parts: [&Tensor<1>; N]) -> [f32; N] {
    let all = Tensor::cat(parts.map(|t| t.clone().detach()).to_vec(), 0);
    let v: Vec<f32> = all.into_data().iter::<f32>().collect();
    std::array::from_fn(|i| v[i])
}

/// Reads the four scalars with one device-to-host transfer.
pub fn read_metrics(out: &LossOutput) -> StepMetrics {
    let v = read_scalars([
        &out.total,
        &out.photometric,
        &out.smoothness,
        &out.automask_fraction,
    ]);
    StepMetrics {
        loss: v[0],
        photometric: v[1],
        smoothness: v[2],
        automask_fraction: v[3],
        ..Default::default()
    }
}

/// The framework's scalars with one device-to-host transfer; `photometric` is the student's
/// plus the teacher's.
pub fn read_framework_metrics(out: &FrameworkLossOutput) -> StepMetrics {
    let photometric = out.student_photometric.clone() + out.teacher_photometric.clone();
    let student_depth = out.student_depth.clone().mean();
    let teacher_depth = out.teacher_depth.clone().mean();
    let v = read_scalars([
        &out.total,
        &photometric,
        &out.smoothness,
        &out.automask_fraction,
        &out.consistency,
        &out.triplet,
        &out.multi_frame_fraction,
        &student_depth,
        &teacher_depth,
    ]);
    StepMetrics {
        loss: v[0],
        photometric: v[1],
        smoothness: v[2],
        automask_fraction: v[3],
        consistency: v[4],
        triplet: v[5],
        multi_frame_fraction: v[6],
        student_depth_mean: v[7],
        teacher_depth_mean: v[8],
    }
}

#[cfg(test)]
mod tests {
    //! The multi-frame framework's step on a hand-built batch: the preset's configuration,
    //! gradients into teacher, student and PoseNet, the adaptive range, the triplet loss
    //! with labels, the augmentation shares, and a few optimiser steps that lower the loss.

    use burn::optim::{AdamConfig, ModuleOptimizer};
    use burn::tensor::{Device, Tensor, TensorData};
    use scipad_model::params::gradient_coverage;

    use super::*;
    use crate::config::DepthNetKind;
    use crate::model::build_model;

    const H: usize = 64;
    const W: usize = 96;

    fn config(extra: &[&str]) -> TrainConfig {
        let mut overrides: Vec<String> = [
            "loss.preset=scipad_release",
            "model.size=tiny",
            "data.height=64",
            "data.width=96",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        overrides.extend(extra.iter().map(|s| s.to_string()));
        TrainConfig::load(None, &overrides).unwrap()
    }

    /// A textured frame seen from a camera moved `shift` pixels sideways.
    fn frame(b: usize, shift: f32, device: &Device) -> Tensor<4> {
        let mut v = vec![0f32; b * 3 * H * W];
        for bi in 0..b {
            for c in 0..3 {
                for y in 0..H {
                    for x in 0..W {
                        let (xf, yf) = (x as f32 - shift * (1.0 + y as f32 / H as f32), y as f32);
                        let t = 0.5
                            + 0.2 * (0.31 * xf + 0.17 * yf + c as f32 + bi as f32).sin()
                            + 0.15 * (0.11 * xf * (c as f32 + 1.0) - 0.23 * yf).cos();
                        v[((bi * 3 + c) * H + y) * W + x] = t;
                    }
                }
            }
        }
        Tensor::from_data(TensorData::new(v, [b, 3, H, W]), device)
    }

    fn batch(device: &Device) -> Batch {
        let b = 2;
        let frames = vec![
            frame(b, 0.0, device),
            frame(b, -1.5, device),
            frame(b, 1.5, device),
        ];
        let (fx, fy, cx, cy) = (
            0.58 * W as f32,
            1.92 * H as f32,
            0.5 * W as f32,
            0.5 * H as f32,
        );
        let k: Vec<f32> = (0..b)
            .flat_map(|_| {
                [
                    fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                ]
            })
            .collect();
        let inv_k: Vec<f32> = (0..b)
            .flat_map(|_| {
                [
                    1.0 / fx,
                    0.0,
                    -cx / fx,
                    0.0,
                    0.0,
                    1.0 / fy,
                    -cy / fy,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    1.0,
                ]
            })
            .collect();
        Batch {
            offsets: vec![0, -1, 1],
            frames_aug: frames.clone(),
            frames,
            target_pyramid: None,
            k: Tensor::from_data(TensorData::new(k, [b, 4, 4]), device),
            inv_k: Tensor::from_data(TensorData::new(inv_k, [b, 4, 4]), device),
            labels: None,
        }
    }

    /// `ScipadModel::predict_depth`: the student matches against frame −1; a sample without
    /// one gets the zero pose (whatever its lookup slot holds), exactly the empty cost
    /// volume of a query without any frame −1; the teacher is the DepthNet alone.
    #[test]
    fn the_student_predicts_from_frame_minus_one_and_a_missing_one_is_the_zero_pose() {
        use crate::model::{DepthBranch, DepthQuery};
        use burn::module::Module;
        let device = Device::flex();
        device.seed(5);
        let (model, _) = build_model(&config(&[]).model, &device).unwrap();
        let model = model.valid();
        let batch = batch(&device);
        let predict = |previous: Option<Tensor<4>>, no_previous: Vec<bool>, branch| {
            let q = DepthQuery {
                frame0: batch.frames[0].clone(),
                previous,
                no_previous,
                k: batch.k.clone(),
                inv_k: batch.inv_k.clone(),
            };
            let d = model.predict_depth(q, branch).unwrap().depth;
            d.into_data().iter::<f32>().collect::<Vec<f32>>()
        };
        let previous = || Some(batch.frames[1].clone());
        let student = predict(previous(), vec![false, false], DepthBranch::Student);
        let teacher = predict(previous(), vec![false, false], DepthBranch::Teacher);
        let empty = predict(None, vec![true, true], DepthBranch::Student);
        let mixed = predict(previous(), vec![false, true], DepthBranch::Student);
        let direct: Vec<f32> = {
            let disp = model.depth.forward(batch.frames[0].clone()).unwrap().disp[0].clone();
            model
                .depth
                .depth(disp)
                .depth
                .into_data()
                .iter::<f32>()
                .collect()
        };
        assert_eq!(teacher, direct, "the teacher is the DepthNet");
        let n = student.len() / 2;
        let max_diff = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        // At initialisation the student responds weakly to its cost volume (measured 4e-5 m).
        assert!(
            max_diff(&student, &empty) > 1e-6,
            "frame -1 changes the student's depth"
        );
        assert!(
            max_diff(&student, &teacher) > 1e-4,
            "the student is its own network"
        );
        assert!(
            max_diff(&mixed[..n], &student[..n]) < 1e-5,
            "sample 0 keeps its frame -1"
        );
        assert!(
            max_diff(&mixed[n..], &empty[n..]) < 1e-5,
            "sample 1 has none"
        );
    }

    #[test]
    fn the_release_preset_sets_its_values_under_the_users() {
        let c = config(&[]);
        assert_eq!(c.model.depth, DepthNetKind::Manydepth);
        assert_eq!(c.model.max_depth, 80.0);
        assert_eq!(c.loss.smoothness_weight, 0.0);
        assert_eq!((c.loss.triplet_weight, c.loss.triplet_margin), (0.1, 0.35));
        assert_eq!((c.optim.batch_size, c.optim.epochs), (8, 30));
        assert_eq!(c.optim.lr_milestones, vec![15]);
        // The user's own keys win over the preset's.
        assert_eq!(config(&["model.max_depth=90"]).model.max_depth, 90.0);
        // The defaults stay Monodepth2's.
        let d = TrainConfig::default();
        assert_eq!(
            (d.model.depth, d.loss.preset),
            (DepthNetKind::Single, LossPreset::Monodepth2)
        );
        assert_eq!(d.loss.smoothness_weight, 0.001);
        // A framework preset needs the student, and the student a framework preset.
        let err = TrainConfig::load(
            None,
            &["loss.preset=tridepth".into(), "model.depth=single".into()],
        )
        .unwrap_err();
        assert!(err.to_string().contains("model.depth"), "{err}");
        let err = TrainConfig::load(None, &["model.depth=manydepth".into()]).unwrap_err();
        assert!(err.to_string().contains("model.depth"), "{err}");
        let err = TrainConfig::load(None, &["loss.preset=scipad".into()]).unwrap_err();
        assert!(err.to_string().contains("loss.preset"), "{err}");
        let step = TrainStep::from_config(&c);
        let f = step.framework.unwrap();
        assert_eq!(
            (f.max_depth, f.smoothness_weight, f.triplet.weight),
            (80.0, 0.0, 0.1)
        );
    }

    #[test]
    fn augmentation_shares_are_a_quarter_each() {
        let step = TrainStep::from_config(&config(&[]));
        let device = Device::flex();
        device.seed(1);
        let (stat, zero) = step.draw_matching_augmentation(8000, &device);
        let share = |v: &[bool]| v.iter().filter(|&&x| x).count() as f64 / v.len() as f64;
        assert!((share(&stat) - 0.25).abs() < 0.02, "{}", share(&stat));
        assert!((share(&zero) - 0.25).abs() < 0.02, "{}", share(&zero));
        assert!(stat.iter().zip(&zero).all(|(a, b)| !(*a && *b)));
        let off = TrainStep::from_config(&config(&["loss.matching_augmentation=false"]));
        let (stat, zero) = off.draw_matching_augmentation(100, &device);
        assert!(stat.iter().chain(&zero).all(|&x| !x));
    }

    #[test]
    fn framework_step_reaches_every_network_and_moves_the_depth_range() {
        // Auto-masking off: on this tiny batch at random initialisation the identity error can
        // beat the warped error at every pixel of a scale (or of all of them), and the release
        // preset has no smoothness term, so that scale's decoder head (or the whole teacher)
        // gets no gradient. That happened for 3 of 24 seeds (the flex generator is one per
        // process, so tests running beside this one change its draws).
        let c = config(&["loss.automask=false"]);
        let device = Device::flex().autodiff();
        device.seed(3);
        let (model, _) = build_model(&c.model, &device).unwrap();
        let step = TrainStep::from_config(&c);
        let batch = batch(&device);
        let out = step.forward_framework(&model, &batch, None).unwrap();
        let m = read_framework_metrics(&out);
        assert!(m.loss.is_finite() && m.loss > 0.0, "{m:?}");
        assert!(m.consistency >= 0.0 && m.triplet == 0.0, "{m:?}");
        assert!((0.0..=1.0).contains(&m.multi_frame_fraction), "{m:?}");
        // The branches' mean depths are each its own map's mean, within the networks' range.
        let mean = |t: &Tensor<4>| -> f32 {
            let v: Vec<f32> = t.clone().into_data().iter::<f32>().collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        let range = c.model.min_depth as f32..=c.model.max_depth as f32;
        for (name, logged, map) in [
            ("student", m.student_depth_mean, &out.student_depth),
            ("teacher", m.teacher_depth_mean, &out.teacher_depth),
        ] {
            let direct = mean(map);
            assert!(range.contains(&logged), "{name}: {m:?}");
            assert!(
                (logged - direct).abs() <= 1e-4 * direct,
                "{name}: {logged} vs {direct}"
            );
        }
        let grads = out.total.backward();
        for (name, coverage) in [
            ("teacher", gradient_coverage(&model.depth, &grads)),
            (
                "student",
                gradient_coverage(model.multi.as_ref().unwrap(), &grads),
            ),
        ] {
            assert!(coverage.is_complete(), "{name}: {coverage:#?}");
        }
        let pose = gradient_coverage(&model.pose, &grads);
        assert!(
            pose.trainable > 0 && pose.non_finite.is_empty(),
            "{pose:#?}"
        );
        assert!(
            pose.trainable_without_grad.len() < pose.trainable / 2,
            "the PoseNet is trained through the teacher's loss: {pose:#?}"
        );

        // `gradients` also moves the adaptive range towards the teacher's depth.
        let before = model.multi.as_ref().unwrap().depth_bin_tracker();
        let (_, metrics) = step.gradients(&model, &batch, 1).unwrap();
        assert!(metrics.loss.is_finite());
        let after = model.multi.as_ref().unwrap().depth_bin_tracker();
        assert_ne!(before, after);

        // Labels turn the triplet loss on.
        let labels: Vec<f32> = (0..2 * H * W)
            .map(|i| if (i % W) < W / 2 { 1.0 } else { 2.0 })
            .collect();
        let labels = Tensor::<4>::from_data(TensorData::new(labels, [2, 1, H, W]), &device);
        let (_, metrics) = step
            .gradients_with_labels(&model, &batch, Some(labels), 2)
            .unwrap();
        assert!(metrics.triplet > 0.0, "{metrics:?}");
    }

    /// Every float tensor of `m` (parameters and running statistics), in visiting order.
    fn values<M: burn::module::Module>(m: &M) -> Vec<f32> {
        struct Values(Vec<f32>);
        impl burn::module::ModuleVisitor for Values {
            fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
                self.0.extend(p.val().into_data().iter::<f32>());
            }
        }
        let mut v = Values(Vec::new());
        m.visit(&mut v);
        v.0
    }

    #[test]
    fn the_teacher_freezes_at_its_epoch_and_the_student_trains_on() {
        use crate::schedule::learning_rate_at;
        use crate::trainer::Trainer;
        let c = config(&[
            "loss.automask=false",
            "loss.matching_augmentation=false",
            "optim.freeze_teacher_epoch=1",
        ]);
        let (mut trainer, _) = Trainer::new(c, &Device::flex()).unwrap();
        let batch = batch(trainer.device());
        let state = |t: &Trainer| {
            let m = t.model();
            (
                values(&m.depth),
                values(&m.pose),
                values(m.multi.as_ref().unwrap()),
            )
        };
        // Epoch 0 (one step per epoch): everything trains.
        trainer.prepare_epoch(0, 1);
        let start = state(&trainer);
        trainer.train_step(batch.clone(), 1e-3).unwrap();
        assert!(!trainer.teacher_frozen());
        let after_first = state(&trainer);
        assert_ne!(
            start.0, after_first.0,
            "the teacher trains before the freeze"
        );
        assert_ne!(
            start.1, after_first.1,
            "the PoseNet trains before the freeze"
        );
        let unfrozen = trainer.snapshot();

        // Epoch 1: teacher and PoseNet (weights and BatchNorm statistics) and the depth-bin
        // range stay as they are; the student trains on.
        trainer.prepare_epoch(1, 1);
        assert!(trainer.teacher_frozen());
        let range = trainer.model().multi.as_ref().unwrap().depth_bin_tracker();
        trainer.train_step(batch.clone(), 1e-3).unwrap();
        assert_eq!(
            range,
            trainer.model().multi.as_ref().unwrap().depth_bin_tracker(),
            "the depth-bin range follows a frozen teacher"
        );
        let after_second = state(&trainer);
        assert_eq!(after_first.0, after_second.0, "the frozen teacher moved");
        assert_eq!(after_first.1, after_second.1, "the frozen PoseNet moved");
        assert_ne!(
            after_first.2, after_second.2,
            "the student stopped training"
        );

        // A rollback to before the freeze thaws it again.
        trainer.rollback(&unfrozen);
        assert!(!trainer.teacher_frozen());

        // ManyDepth's schedule starts again at the freeze; SCIPaD's release never freezes.
        let many = TrainConfig::load(None, &["loss.preset=manydepth".into()]).unwrap();
        assert_eq!(many.optim.freeze_teacher_epoch, 15);
        let rates: Vec<f64> = [14, 15, 29, 30]
            .iter()
            .map(|&e| learning_rate_at(&many, e))
            .collect();
        assert_eq!(rates, vec![1e-4, 1e-4, 1e-4, 1e-4 * 0.1]);
        let release = config(&[]);
        assert_eq!(release.optim.freeze_teacher_epoch, 0);
        assert_eq!(learning_rate_at(&release, 15), 1e-4 * 0.1);
        // The single-frame DepthNet has no teacher to freeze.
        let err = TrainConfig::load(None, &["optim.freeze_teacher_epoch=3".into()]).unwrap_err();
        assert!(
            err.to_string().contains("optim.freeze_teacher_epoch"),
            "{err}"
        );
    }

    #[test]
    fn a_few_adam_steps_lower_the_framework_loss_on_one_batch() {
        let c = config(&[
            "loss.matching_augmentation=false",
            "model.pose_net=baseline",
        ]);
        let device = Device::flex().autodiff();
        device.seed(5);
        let (mut model, _) = build_model(&c.model, &device).unwrap();
        let step = TrainStep::from_config(&c);
        let batch = batch(&device);
        let mut optim: ModuleOptimizer = AdamConfig::new().init();
        let mut losses = Vec::new();
        for i in 0..8 {
            device.seed(100 + i);
            let (grads, metrics) = step.gradients(&model, &batch, i).unwrap();
            losses.push(metrics.loss);
            model = optim.step(1e-3, model, grads);
        }
        assert!(losses[7] < losses[0], "{losses:?}");
    }
}
