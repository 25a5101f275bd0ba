//! One training step: both networks, the Monodepth2 objective, gradients.
//!
//! Monodepth2's `process_batch` with `frame_ids = [0, -1, 1]`:
//! - DepthNet sees the colour-augmented target; the objective sees un-augmented frames.
//! - The baseline PoseNet sees each pair in temporal order (`[−1, 0]`, `[0, +1]`) and the
//!   transform of a preceding frame is inverted. The SCIPaD PoseNet sees frame 0, the source,
//!   DepthNet's scale-0 depth of frame 0 and `K⁻¹`, and says itself whether to invert.
//!
//! The step is split into [`TrainStep::gradients`] and the optimiser update (in
//! [`crate::trainer`]) so a data-parallel replica can average gradients in between.

use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use scipad_geometry::pose::transformation_from_parameters;
use scipad_model::pose_scipad::{ScipadPoseInput, SourceFrame};
use scipad_objective::loss::{LossInputs, LossOutput, MonodepthLossConfig};

use crate::batch::Batch;
use crate::config::TrainConfig;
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
}

/// The forward pass and objective of a training step.
#[derive(Debug, Clone)]
pub struct TrainStep {
    pub loss: MonodepthLossConfig,
}

impl TrainStep {
    /// The objective configuration from the `[loss]` and `[model]` sections.
    pub fn from_config(config: &TrainConfig) -> Self {
        let l = &config.loss;
        TrainStep {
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
        let target = batch.offsets.iter().position(|&o| o == 0).ok_or_else(|| {
            TrainError::Batch(format!(
                "offsets {:?} have no target frame 0",
                batch.offsets
            ))
        })?;
        let model_err = |e: &dyn std::fmt::Display| TrainError::Model(e.to_string());
        let depth_out = model
            .depth
            .forward(batch.frames_aug[target].clone())
            .map_err(|e| model_err(&e))?;
        let disparities: Vec<Tensor<4>> = depth_out.disp.to_vec();
        let depth0 = model.depth.depth(disparities[0].clone()).depth; // [B, 1, H, W]

        let b = batch.k.dims()[0];
        let mut sources = Vec::new();
        let mut transforms = Vec::new();
        for (i, &offset) in batch.offsets.iter().enumerate() {
            if offset == 0 {
                continue;
            }
            let frame0 = batch.frames_aug[target].clone();
            let source = batch.frames_aug[i].clone();
            let (pose, invert) = match &model.pose {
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
                        .forward(ScipadPoseInput {
                            frame0,
                            source,
                            source_frame: if offset < 0 {
                                SourceFrame::Previous
                            } else {
                                SourceFrame::Next
                            },
                            depth0: depth0.clone(),
                            inv_k: batch.inv_k.clone(),
                        })
                        .map_err(|e| model_err(&e))?;
                    (out.pose, out.invert)
                }
            };
            transforms.push(transformation_from_parameters(
                pose.axisangle.reshape([b, 3]),
                pose.translation.reshape([b, 3]),
                invert,
            ));
            sources.push(batch.frames[i].clone());
        }
        if sources.is_empty() {
            return Err(TrainError::Batch(format!(
                "offsets {:?} have no source frame",
                batch.offsets
            )));
        }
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

/// Reads the four scalars with one device-to-host transfer.
pub fn read_metrics(out: &LossOutput) -> StepMetrics {
    let all = Tensor::cat(
        vec![
            out.total.clone().detach(),
            out.photometric.clone().detach(),
            out.smoothness.clone().detach(),
            out.automask_fraction.clone().detach(),
        ],
        0,
    );
    let v: Vec<f32> = all.into_data().iter::<f32>().collect();
    StepMetrics {
        loss: v[0],
        photometric: v[1],
        smoothness: v[2],
        automask_fraction: v[3],
    }
}
