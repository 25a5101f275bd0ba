//! The objective of the multi-frame framework SCIPaD reports its depth in: ManyDepth's
//! single-frame teacher and multi-frame student trained together, TriDepth's triplet loss,
//! and the per-scale weighting of SCIPaD's released code, as one configurable objective
//! with a preset for each of ManyDepth, TriDepth and SCIPaD's release (Table IV).
//!
//! Sources (read, not copied): fengyi233/SCIPaD `trainer.py` (commit 9d24467) and
//! `utils/config/defaults.py`, `configs/kitti_raw.yaml`; nianticlabs/manydepth
//! `manydepth/trainer.py` and `options.py` (commit a36212b); xingyuuchen/tri-depth
//! `manydepth/trainer.py` and `options.py` (commit 4ae4085).
//!
//! Per branch and scale `s` (`compute_losses`, SCIPaD `trainer.py:421-518`):
//! 1. The disparity of scale `s` is upsampled to full resolution (bilinear, align-corners
//!    false) and turned into depth with `min_depth` / `max_depth` (`trainer.py:344-351`).
//! 2. Each source is warped into the target with it; the per-pixel minimum over sources of
//!    `0.85 · SSIM + 0.15 · L1` is the reprojection error (`trainer.py:433-461`). The
//!    identity errors do not enter that minimum (unlike Monodepth2).
//! 3. Teacher: the error is averaged over the auto-mask, warped ≤ identity + 1e-5·noise
//!    (`trainer.py:463-486`). Student: averaged over the multi-frame mask (trusted cost
//!    volume, sample not augmented), and the consistency loss pulls its depth towards the
//!    teacher's detached depth elsewhere (`trainer.py:474-495`); the poses are detached
//!    for the student (`trainer.py:355-358`).
//! 4. `(reprojection + consistency) / 2^s`, summed over scales (`trainer.py:508-509`); ManyDepth
//!    instead adds the scales with weight 1 and divides by their number (`manydepth/
//!    trainer.py:672-682`). Smoothness (ManyDepth, TriDepth: `1e-3 / 2^s` of the edge-aware
//!    term) is absent from SCIPaD's release.
//! 5. Each branch adds `weight · triplet` on its own decoder features when labels are given
//!    (`trainer.py:512-516`; `compute_losses` runs once per branch, so both get it).
//! 6. The total is the student's loss plus the teacher's (`trainer.py:262-264`) while the
//!    teacher trains.

use burn::prelude::*;
use burn::tensor::Distribution;
use scipad_geometry::resize::resize_bilinear;
use scipad_geometry::warp::reproject;
use serde::{Deserialize, Serialize};

use crate::loss::disp_to_depth;
use crate::multiframe::{
    automask, consistency_loss, masked_mean, multi_frame_masks, MultiFrameMaskOptions,
};
use crate::photometric::{reprojection_error, PhotometricWeights};
use crate::smoothness::{edge_aware_smoothness, mean_normalise};
use crate::triplet::TripletLossConfig;
use crate::{expect_shape, ObjectiveError};

/// How the per-scale losses are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleWeighting {
    /// Weight 1 per scale, total divided by the number of scales (Monodepth2, ManyDepth).
    Mean,
    /// Scale `s` weighted `1 / 2^s`, summed (TriDepth, SCIPaD's release).
    HalvingSum,
}

/// Every weight and switch of the framework objective. Defaults are SCIPaD's release.
#[derive(Config, Debug, PartialEq)]
pub struct FrameworkLossConfig {
    /// SSIM weight of the photometric error (0.85).
    #[config(default = 0.85)]
    pub ssim_weight: f64,
    /// L1 weight of the photometric error (0.15).
    #[config(default = 0.15)]
    pub l1_weight: f64,
    /// Edge-aware smoothness weight at scale 0, `/ 2^s` at scale `s` (SCIPaD: none; ManyDepth
    /// and TriDepth `options.py`: 1e-3).
    #[config(default = 0.0)]
    pub smoothness_weight: f64,
    /// Number of scales (4).
    #[config(default = 4)]
    pub num_scales: usize,
    /// The teacher's auto-mask (on).
    #[config(default = true)]
    pub automask: bool,
    /// Tie-breaking noise of the identity errors (1e-5).
    #[config(default = 1e-5)]
    pub automask_noise: f64,
    /// Average over sources instead of the per-pixel minimum (off).
    #[config(default = false)]
    pub avg_reprojection: bool,
    /// How scales are combined (SCIPaD: halving sum).
    #[config(default = "ScaleWeighting::HalvingSum")]
    pub scale_weighting: ScaleWeighting,
    /// Depth of disparity 1 (0.1 m).
    #[config(default = 0.1)]
    pub min_depth: f64,
    /// Depth of disparity 0 (SCIPaD `defaults.py:48`: 80 m; ManyDepth, TriDepth: 100 m).
    #[config(default = 80.0)]
    pub max_depth: f64,
    /// ManyDepth's motion masking (on; `--disable_motion_masking` off).
    #[config(default = true)]
    pub motion_masking: bool,
    /// Augmented samples get the consistency loss only (on; `--no_matching_augmentation` off).
    #[config(default = true)]
    pub matching_augmentation: bool,
    /// Apply TriDepth's triplet loss when labels are given (SCIPaD, TriDepth: on).
    #[config(default = true)]
    pub use_triplet: bool,
    /// The triplet loss (SCIPaD's release: margin 0.35, weight 0.1).
    #[config(default = "TripletLossConfig::new()")]
    pub triplet: TripletLossConfig,
    /// Include the teacher's own loss (it trains jointly unless frozen).
    #[config(default = true)]
    pub train_teacher: bool,
    /// `align_corners` of the disparity upsampling (false).
    #[config(default = false)]
    pub upsample_align_corners: bool,
    /// `align_corners` of the warp (true; see `scipad_geometry::warp`).
    #[config(default = true)]
    pub warp_align_corners: bool,
}

impl FrameworkLossConfig {
    /// SCIPaD's released objective (its TriDepth framework): no smoothness, `1/2^s`-weighted
    /// sum, triplet margin 0.35 weight 0.1, max depth 80 m.
    pub fn scipad_release() -> Self {
        Self::new()
    }

    /// ManyDepth's objective: smoothness 1e-3, mean over scales, no triplet loss, 100 m.
    pub fn manydepth() -> Self {
        Self::new()
            .with_smoothness_weight(1e-3)
            .with_scale_weighting(ScaleWeighting::Mean)
            .with_use_triplet(false)
            .with_max_depth(100.0)
    }

    /// TriDepth's objective: ManyDepth's with the `1/2^s` sum and the triplet loss at its
    /// own isolated margin 0.65 (`options.py:31`).
    pub fn tridepth() -> Self {
        Self::new()
            .with_smoothness_weight(1e-3)
            .with_max_depth(100.0)
            .with_triplet(TripletLossConfig::new().with_margin(0.65))
    }

    /// Checks the values.
    ///
    /// # Errors
    /// [`ObjectiveError::Invalid`] naming the key.
    pub fn validate(&self) -> Result<(), ObjectiveError> {
        let invalid = |key: &str, message: String| {
            Err(ObjectiveError::Invalid {
                field: format!("FrameworkLossConfig.{key}"),
                message,
            })
        };
        if self.num_scales == 0 {
            return invalid("num_scales", "must be at least 1".into());
        }
        for (key, v) in [
            ("ssim_weight", self.ssim_weight),
            ("l1_weight", self.l1_weight),
            ("smoothness_weight", self.smoothness_weight),
            ("automask_noise", self.automask_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(key, format!("must be finite and >= 0, got {v}"));
            }
        }
        if !(self.min_depth.is_finite() && self.min_depth > 0.0 && self.max_depth > self.min_depth)
        {
            return invalid(
                "max_depth",
                format!(
                    "need 0 < min_depth < max_depth, got {} and {}",
                    self.min_depth, self.max_depth
                ),
            );
        }
        if self.use_triplet {
            self.triplet.validate()?;
        }
        Ok(())
    }
}

/// One depth network's outputs.
#[derive(Debug, Clone)]
pub struct BranchInputs {
    /// Sigmoid disparities per scale, `[B, 1, H / 2^s, W / 2^s]`.
    pub disparities: Vec<Tensor<4>>,
    /// Decoder features per scale (`DecoderOutput::features`), for the triplet loss.
    pub features: Option<Vec<Tensor<4>>>,
}

/// Everything the framework objective needs; frames are the un-augmented ones.
#[derive(Debug, Clone)]
pub struct FrameworkLossInputs {
    /// Frame 0, `[B, 3, H, W]`.
    pub target: Tensor<4>,
    /// Frame 0 at each scale for the smoothness term (as `LossInputs::target_pyramid`).
    pub target_pyramid: Option<Vec<Tensor<4>>>,
    /// The source frames, `[B, 3, H, W]` each.
    pub sources: Vec<Tensor<4>>,
    /// Intrinsics and inverse at full resolution, `[B, 4, 4]`.
    pub k: Tensor<3>,
    /// Inverse intrinsics at full resolution, `[B, 4, 4]`.
    pub inv_k: Tensor<3>,
    /// Target → source transforms from the PoseNet, `[B, 4, 4]` each (detached here for the
    /// student).
    pub transforms: Vec<Tensor<3>>,
    /// The single-frame teacher (DepthNet).
    pub teacher: BranchInputs,
    /// The multi-frame student (ManyDepthNet).
    pub student: BranchInputs,
    /// The cost volume's confidence, `[B, 1, H/4, W/4]`.
    pub confidence: Tensor<4>,
    /// The cost volume's matching depth, `[B, 1, H/4, W/4]`.
    pub matching_depth: Tensor<4>,
    /// Per sample: given the static-frame or zero-pose augmentation.
    pub augmented: Vec<bool>,
    /// Semantic labels of frame 0, `[B, 1, H, W]`; `None` turns the triplet loss off.
    pub labels: Option<Tensor<4>>,
}

/// The objective and its parts, each `[1]`.
#[derive(Debug, Clone)]
pub struct FrameworkLossOutput {
    /// What is minimised: student + teacher (when it trains).
    pub total: Tensor<1>,
    /// The student's loss.
    pub student: Tensor<1>,
    /// The teacher's loss.
    pub teacher: Tensor<1>,
    /// Student reprojection, weighted and combined over scales as the total is.
    pub student_photometric: Tensor<1>,
    /// Teacher reprojection, likewise.
    pub teacher_photometric: Tensor<1>,
    /// Consistency loss, likewise.
    pub consistency: Tensor<1>,
    /// Smoothness of both branches, likewise.
    pub smoothness: Tensor<1>,
    /// `weight ·` triplet loss of both branches (0 without labels).
    pub triplet: Tensor<1>,
    /// Fraction of pixels the teacher's auto-mask drops (mean over scales), detached.
    pub automask_fraction: Tensor<1>,
    /// Fraction of pixels where the student's reprojection applies, detached.
    pub multi_frame_fraction: Tensor<1>,
    /// The teacher's full-resolution scale-0 depth, `[B, 1, H, W]`, detached (for
    /// `DepthBinTracker::update_from_teacher`).
    pub teacher_depth: Tensor<4>,
    /// The student's, the same way (its mean is logged: where a collapsing student goes).
    pub student_depth: Tensor<4>,
}

struct BranchLoss {
    total: Tensor<1>,
    photometric: Tensor<1>,
    consistency: Tensor<1>,
    smoothness: Tensor<1>,
    triplet: Tensor<1>,
}

impl FrameworkLossConfig {
    fn full_depths(
        &self,
        disparities: &[Tensor<4>],
        [h, w]: [usize; 2],
    ) -> Result<Vec<Tensor<4>>, ObjectiveError> {
        disparities[..self.num_scales]
            .iter()
            .map(|d| {
                let full = if d.dims()[2..] == [h, w] {
                    d.clone()
                } else {
                    resize_bilinear(d.clone(), [h, w], self.upsample_align_corners)?
                };
                Ok(disp_to_depth(full, self.min_depth, self.max_depth))
            })
            .collect()
    }

    fn reduce_sources(&self, errors: Vec<Tensor<4>>) -> Tensor<4> {
        let all = Tensor::cat(errors, 1); // [B, S, H, W]
        if self.avg_reprojection {
            all.mean_dim(1)
        } else {
            all.min_dim(1)
        }
    }

    fn scale_factor(&self, s: usize) -> f64 {
        match self.scale_weighting {
            ScaleWeighting::Mean => 1.0,
            ScaleWeighting::HalvingSum => 1.0 / f64::powi(2.0, s as i32),
        }
    }

    fn combine(&self, terms: Vec<Tensor<1>>) -> Tensor<1> {
        let n = terms.len();
        let sum = Tensor::cat(terms, 0).sum();
        match self.scale_weighting {
            ScaleWeighting::Mean => sum.div_scalar(n as f64),
            ScaleWeighting::HalvingSum => sum,
        }
    }

    /// Evaluates the objective.
    ///
    /// # Shapes
    /// See [`FrameworkLossInputs`]; every output but `teacher_depth` is `[1]`.
    ///
    /// # Errors
    /// [`ObjectiveError`] naming the configuration key or input that does not fit.
    pub fn compute(
        &self,
        inputs: FrameworkLossInputs,
    ) -> Result<FrameworkLossOutput, ObjectiveError> {
        self.validate()?;
        let FrameworkLossInputs {
            target,
            target_pyramid,
            sources,
            k,
            inv_k,
            transforms,
            teacher,
            student,
            confidence,
            matching_depth,
            augmented,
            labels,
        } = inputs;
        let [b, c, h, w] = target.dims();
        if sources.is_empty() || sources.len() != transforms.len() {
            return Err(ObjectiveError::Invalid {
                field: "FrameworkLossInputs.sources".into(),
                message: format!(
                    "one or more sources with one transform each: {} sources, {} transforms",
                    sources.len(),
                    transforms.len()
                ),
            });
        }
        for (i, s) in sources.iter().enumerate() {
            expect_shape(
                format!("FrameworkLossInputs.sources[{i}]"),
                &[b, c, h, w],
                &s.dims(),
            )?;
        }
        for (name, branch) in [("teacher", &teacher), ("student", &student)] {
            if branch.disparities.len() < self.num_scales {
                return Err(ObjectiveError::Invalid {
                    field: format!("FrameworkLossInputs.{name}.disparities"),
                    message: format!(
                        "{} scales given, num_scales = {}",
                        branch.disparities.len(),
                        self.num_scales
                    ),
                });
            }
        }
        let weights = PhotometricWeights {
            ssim: self.ssim_weight,
            l1: self.l1_weight,
        };
        let teacher_depths = self.full_depths(&teacher.disparities, [h, w])?;
        let student_depths = self.full_depths(&student.disparities, [h, w])?;
        let teacher_depth = teacher_depths[0].clone().detach();
        let masks = multi_frame_masks(
            confidence,
            matching_depth,
            teacher_depth.clone(),
            &augmented,
            MultiFrameMaskOptions {
                motion_masking: self.motion_masking,
                matching_augmentation: self.matching_augmentation,
            },
        )?;
        let identity = if self.automask {
            let errors = sources
                .iter()
                .map(|s| reprojection_error(s.clone(), target.clone(), weights))
                .collect::<Result<Vec<_>, _>>()?;
            Some(self.reduce_sources(errors))
        } else {
            None
        };
        let detached: Vec<Tensor<3>> = transforms.iter().map(|t| t.clone().detach()).collect();
        let device = target.device();
        let zero = || Tensor::<1>::zeros([1], &device);

        let warped_min =
            |depth: &Tensor<4>, transforms: &[Tensor<3>]| -> Result<Tensor<4>, ObjectiveError> {
                let errors = sources
                    .iter()
                    .zip(transforms)
                    .map(|(source, t)| -> Result<Tensor<4>, ObjectiveError> {
                        let warped = reproject(
                            source.clone(),
                            depth.clone(),
                            inv_k.clone(),
                            k.clone(),
                            t.clone(),
                            self.warp_align_corners,
                        )?;
                        reprojection_error(warped, target.clone(), weights)
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                Ok(self.reduce_sources(errors))
            };
        let smoothness = |disp: &Tensor<4>, s: usize| -> Result<Tensor<1>, ObjectiveError> {
            if self.smoothness_weight == 0.0 {
                return Ok(zero());
            }
            let [_, _, hs, ws] = disp.dims();
            let image = match &target_pyramid {
                Some(p) => p.get(s).cloned().ok_or_else(|| ObjectiveError::Invalid {
                    field: "FrameworkLossInputs.target_pyramid".into(),
                    message: format!("has {} levels, need {}", p.len(), self.num_scales),
                })?,
                None if (hs, ws) == (h, w) => target.clone(),
                None => resize_bilinear(target.clone().detach(), [hs, ws], false)?,
            };
            Ok(edge_aware_smoothness(mean_normalise(disp.clone()), image)?
                .mul_scalar(self.smoothness_weight / f64::powi(2.0, s as i32)))
        };
        let triplet = |branch: &BranchInputs| -> Result<Tensor<1>, ObjectiveError> {
            match (&labels, &branch.features) {
                (Some(labels), Some(features)) if self.use_triplet => Ok(self
                    .triplet
                    .compute(features, labels.clone())?
                    .mul_scalar(self.triplet.weight)),
                _ => Ok(zero()),
            }
        };

        // The teacher: auto-masked reprojection.
        let mut per_scale = Vec::new();
        let mut photometric = Vec::new();
        let mut smooth_terms = Vec::new();
        let mut masked = Vec::new();
        for (s, depth) in teacher_depths.iter().enumerate() {
            let error = warped_min(depth, &transforms)?;
            let mask = match &identity {
                Some(identity) => {
                    let noise = Tensor::<4>::random(
                        identity.shape(),
                        Distribution::Normal(0.0, 1.0),
                        &device,
                    )
                    .mul_scalar(self.automask_noise);
                    automask(error.clone(), identity.clone() + noise)
                }
                None => error.ones_like(),
            };
            masked.push(mask.clone().neg().add_scalar(1.0).mean());
            let reprojection = masked_mean(error, mask).mul_scalar(self.scale_factor(s));
            let smooth = smoothness(&teacher.disparities[s], s)?;
            per_scale.push(reprojection.clone() + smooth.clone());
            photometric.push(reprojection);
            smooth_terms.push(smooth);
        }
        let teacher_triplet = triplet(&teacher)?;
        let teacher_loss = BranchLoss {
            total: self.combine(per_scale) + teacher_triplet.clone(),
            photometric: self.combine(photometric),
            consistency: zero(),
            smoothness: self.combine(smooth_terms),
            triplet: teacher_triplet,
        };

        // The student: masked reprojection with detached poses, consistency elsewhere.
        let mut per_scale = Vec::new();
        let mut photometric = Vec::new();
        let mut consistency = Vec::new();
        let mut smooth_terms = Vec::new();
        for (s, depth) in student_depths.iter().enumerate() {
            let error = warped_min(depth, &detached)?;
            let f = self.scale_factor(s);
            let reprojection = masked_mean(error, masks.reprojection.clone()).mul_scalar(f);
            let cons = consistency_loss(
                depth.clone(),
                teacher_depths[s].clone(),
                masks.consistency.clone(),
            )?
            .mul_scalar(f);
            let smooth = smoothness(&student.disparities[s], s)?;
            per_scale.push(reprojection.clone() + cons.clone() + smooth.clone());
            photometric.push(reprojection);
            consistency.push(cons);
            smooth_terms.push(smooth);
        }
        let student_triplet = triplet(&student)?;
        let student_loss = BranchLoss {
            total: self.combine(per_scale) + student_triplet.clone(),
            photometric: self.combine(photometric),
            consistency: self.combine(consistency),
            smoothness: self.combine(smooth_terms),
            triplet: student_triplet,
        };

        let total = if self.train_teacher {
            student_loss.total.clone() + teacher_loss.total.clone()
        } else {
            student_loss.total.clone()
        };
        Ok(FrameworkLossOutput {
            total,
            student: student_loss.total,
            teacher: teacher_loss.total,
            student_photometric: student_loss.photometric,
            teacher_photometric: teacher_loss.photometric,
            consistency: student_loss.consistency,
            smoothness: student_loss.smoothness + teacher_loss.smoothness,
            triplet: student_loss.triplet + teacher_loss.triplet,
            automask_fraction: Tensor::cat(masked, 0).mean().detach(),
            multi_frame_fraction: masks.reprojection.mean().detach(),
            teacher_depth,
            student_depth: student_depths[0].clone().detach(),
        })
    }
}
