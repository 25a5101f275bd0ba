//! The whole Monodepth2 objective over all scales (`trainer.py`'s `generate_images_pred` +
//! `compute_losses`, with `v1_multiscale` off), from typed inputs.
//!
//! For every scale `s`:
//! 1. the disparity of scale `s` is upsampled to full resolution with our differentiable
//!    bilinear resize (`align_corners = false`, as Monodepth2's `F.interpolate` default) and
//!    turned into depth (`disp_to_depth` with `min_depth` / `max_depth`);
//! 2. each source frame is warped into the target with that depth, the full-resolution `K`,
//!    `K⁻¹` and its relative transform (grid sampling, border padding, corner-aligned: see
//!    `scipad_geometry::warp`);
//! 3. photometric error per source, per-pixel minimum, auto-masking
//!    ([`crate::photometric`]), averaged over pixels;
//! 4. plus `smoothness_weight / 2^s` times the edge-aware smoothness of the mean-normalised
//!    disparity of scale `s` against the target image at scale `s`.
//!
//! The total is the mean of the per-scale losses.

use burn::prelude::*;
use scipad_geometry::resize::resize_bilinear;
use scipad_geometry::warp::reproject;

use crate::photometric::{
    min_reprojection, reprojection_error, MinReprojectionOptions, PhotometricWeights,
};
use crate::smoothness::{edge_aware_smoothness, mean_normalise};
use crate::{expect_shape, ObjectiveError};

/// Every weight and switch of the objective. Defaults are Monodepth2's.
#[derive(Config, Debug, PartialEq)]
pub struct MonodepthLossConfig {
    /// Weight of the SSIM term of the photometric error (Monodepth2: 0.85).
    #[config(default = 0.85)]
    pub ssim_weight: f64,
    /// Weight of the L1 term of the photometric error (Monodepth2: 0.15).
    #[config(default = 0.15)]
    pub l1_weight: f64,
    /// Smoothness weight at scale 0; scale `s` uses `smoothness_weight / 2^s` (1e-3).
    #[config(default = 1e-3)]
    pub smoothness_weight: f64,
    /// Number of disparity scales (4).
    #[config(default = 4)]
    pub num_scales: usize,
    /// Auto-masking with the identity reprojection (on).
    #[config(default = true)]
    pub automask: bool,
    /// Standard deviation of the tie-breaking noise on the identity errors (1e-5).
    #[config(default = 1e-5)]
    pub automask_noise: f64,
    /// Average the errors over sources instead of the per-pixel minimum (off).
    #[config(default = false)]
    pub avg_reprojection: bool,
    /// Depth of disparity 1 (Monodepth2: 0.1 m).
    #[config(default = 0.1)]
    pub min_depth: f64,
    /// Depth of disparity 0 (Monodepth2: 100 m; SCIPaD's release uses 80 m).
    #[config(default = 100.0)]
    pub max_depth: f64,
    /// `align_corners` of the disparity upsampling (false, as Monodepth2's `F.interpolate`).
    #[config(default = false)]
    pub upsample_align_corners: bool,
    /// `align_corners` of the warp's grid sampling: true matches the `W − 1` normalisation
    /// (Monodepth2 on the PyTorch it was written for); false reproduces its released code on
    /// PyTorch ≥ 1.3. See `scipad_geometry::warp`.
    #[config(default = true)]
    pub warp_align_corners: bool,
}

/// What the objective needs, all at full resolution `H × W` unless said otherwise.
///
/// The frames here are the **un-augmented** ones: colour augmentation (brightness, contrast,
/// saturation, hue jitter) is applied only to the copies that go into the depth and pose
/// networks. The photometric loss compares real pixel values across frames, and jitter that
/// differs between frames (or that is not what the camera saw) would be penalised as a
/// reprojection error.
#[derive(Debug, Clone)]
pub struct LossInputs {
    /// The target frame (frame 0), `[B, 3, H, W]`, values in `[0, 1]`.
    pub target: Tensor<4>,
    /// Optionally the target at each scale `s`, `[B, 3, h_s, w_s]` matching
    /// `disparities[s]`, for the smoothness term (Monodepth2 takes them from the data loader,
    /// resized with antialiasing). `None`: the target is resized here (bilinear,
    /// `align_corners = false`, no antialias).
    pub target_pyramid: Option<Vec<Tensor<4>>>,
    /// The source frames (e.g. frames −1 and +1), each `[B, 3, H, W]`.
    pub sources: Vec<Tensor<4>>,
    /// The network's sigmoid disparities, one per scale, `[B, 1, h_s, w_s]` (usually
    /// `h_s = H / 2^s`).
    pub disparities: Vec<Tensor<4>>,
    /// Intrinsics at full resolution, `[B, 4, 4]`.
    pub k: Tensor<3>,
    /// Their inverse, `[B, 4, 4]`.
    pub inv_k: Tensor<3>,
    /// Per source, the transform taking target-camera points into that source camera
    /// (Monodepth2's `cam_T_cam`), `[B, 4, 4]`, e.g. from
    /// `scipad_geometry::pose::transformation_from_parameters`.
    pub transforms: Vec<Tensor<3>>,
}

/// The objective and its parts. `total = photometric + smoothness`.
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// Mean over scales of the per-scale loss, `[1]`: what is minimised.
    pub total: Tensor<1>,
    /// Loss of each scale (photometric + weighted smoothness), `[1]` each.
    pub per_scale: Vec<Tensor<1>>,
    /// Mean over scales of the photometric term, `[1]`.
    pub photometric: Tensor<1>,
    /// Mean over scales of the weighted smoothness term (`weight / 2^s · smoothness_s`), `[1]`.
    pub smoothness: Tensor<1>,
    /// Fraction of pixels where an identity reprojection won (the auto-masked, ignored
    /// pixels), averaged over scales, `[1]`, detached; 0 without auto-masking.
    pub automask_fraction: Tensor<1>,
}

/// Monodepth2's `disp_to_depth`: sigmoid disparity in `[0, 1]` to depth in
/// `[min_depth, max_depth]`, through `scaled = 1/max + (1/min − 1/max) · disp`, depth =
/// `1 / scaled`.
///
/// # Shapes
/// - `disp`: any; returns the same shape.
pub fn disp_to_depth<const D: usize>(disp: Tensor<D>, min_depth: f64, max_depth: f64) -> Tensor<D> {
    let min_disp = 1.0 / max_depth;
    let max_disp = 1.0 / min_depth;
    disp.mul_scalar(max_disp - min_disp)
        .add_scalar(min_disp)
        .recip()
}

impl MonodepthLossConfig {
    /// Checks the configuration values.
    ///
    /// # Errors
    /// [`ObjectiveError::Invalid`] naming the key.
    pub fn validate(&self) -> Result<(), ObjectiveError> {
        let invalid = |key: &str, message: String| {
            Err(ObjectiveError::Invalid {
                field: format!("MonodepthLossConfig.{key}"),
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
        if !(self.min_depth.is_finite() && self.min_depth > 0.0) {
            return invalid("min_depth", format!("must be > 0, got {}", self.min_depth));
        }
        if !(self.max_depth.is_finite() && self.max_depth > self.min_depth) {
            return invalid(
                "max_depth",
                format!(
                    "must be > min_depth ({}), got {}",
                    self.min_depth, self.max_depth
                ),
            );
        }
        Ok(())
    }

    /// Evaluates the objective.
    ///
    /// # Shapes
    /// See the fields of [`LossInputs`]; every output is `[1]`.
    ///
    /// # Errors
    /// [`ObjectiveError`] naming the configuration key or the input field that does not fit.
    pub fn compute(&self, inputs: LossInputs) -> Result<LossOutput, ObjectiveError> {
        self.validate()?;
        let LossInputs {
            target,
            target_pyramid,
            sources,
            disparities,
            k,
            inv_k,
            transforms,
        } = inputs;
        let [b, c, h, w] = target.dims();
        check_inputs(
            self.num_scales,
            [b, c, h, w],
            target_pyramid.as_deref(),
            &sources,
            &disparities,
            &k,
            &inv_k,
            &transforms,
        )?;

        let weights = PhotometricWeights {
            ssim: self.ssim_weight,
            l1: self.l1_weight,
        };
        let min_options = MinReprojectionOptions {
            automask: self.automask,
            noise_std: self.automask_noise,
            average_sources: self.avg_reprojection,
        };

        // The identity errors do not depend on the scale: compute them once.
        let identity_errors = if self.automask {
            sources
                .iter()
                .map(|s| reprojection_error(s.clone(), target.clone(), weights))
                .collect::<Result<Vec<_>, _>>()?
        } else {
            Vec::new()
        };

        let mut per_scale = Vec::with_capacity(self.num_scales);
        let mut photometric_terms = Vec::with_capacity(self.num_scales);
        let mut smoothness_terms = Vec::with_capacity(self.num_scales);
        let mut masked = Vec::with_capacity(self.num_scales);
        for (scale, disp) in disparities.into_iter().enumerate() {
            let [_, _, hs, ws] = disp.dims();
            let disp_full = resize_bilinear(disp.clone(), [h, w], self.upsample_align_corners)?; // [B, 1, H, W]
            let depth = disp_to_depth(disp_full, self.min_depth, self.max_depth);

            let warped_errors = sources
                .iter()
                .zip(&transforms)
                .map(|(source, t)| -> Result<Tensor<4>, ObjectiveError> {
                    let warped = reproject(
                        source.clone(),
                        depth.clone(),
                        inv_k.clone(),
                        k.clone(),
                        t.clone(),
                        self.warp_align_corners,
                    )?; // [B, 3, H, W]
                    reprojection_error(warped, target.clone(), weights)
                })
                .collect::<Result<Vec<_>, ObjectiveError>>()?;
            let min = min_reprojection(warped_errors, identity_errors.clone(), min_options)?;
            let photometric = min.error.mean(); // [1]
            masked.push(min.identity_selected.mean());

            let image = match &target_pyramid {
                Some(pyramid) => pyramid[scale].clone(),
                None if (hs, ws) == (h, w) => target.clone(),
                None => resize_bilinear(target.clone().detach(), [hs, ws], false)?,
            };
            let smooth = edge_aware_smoothness(mean_normalise(disp), image)?
                .mul_scalar(self.smoothness_weight / f64::powi(2.0, scale as i32));

            per_scale.push(photometric.clone() + smooth.clone());
            photometric_terms.push(photometric);
            smoothness_terms.push(smooth);
        }

        let mean = |terms: Vec<Tensor<1>>| Tensor::cat(terms, 0).mean(); // [S] -> [1]
        Ok(LossOutput {
            total: mean(per_scale.clone()),
            per_scale,
            photometric: mean(photometric_terms),
            smoothness: mean(smoothness_terms),
            automask_fraction: mean(masked).detach(),
        })
    }
}

#[allow(clippy::too_many_arguments)]
fn check_inputs(
    num_scales: usize,
    [b, c, h, w]: [usize; 4],
    target_pyramid: Option<&[Tensor<4>]>,
    sources: &[Tensor<4>],
    disparities: &[Tensor<4>],
    k: &Tensor<3>,
    inv_k: &Tensor<3>,
    transforms: &[Tensor<3>],
) -> Result<(), ObjectiveError> {
    if sources.is_empty() {
        return Err(ObjectiveError::Invalid {
            field: "LossInputs.sources".into(),
            message: "at least one source frame is needed".into(),
        });
    }
    if transforms.len() != sources.len() {
        return Err(ObjectiveError::Invalid {
            field: "LossInputs.transforms".into(),
            message: format!(
                "one transform per source is needed: {} sources, {} transforms",
                sources.len(),
                transforms.len()
            ),
        });
    }
    if disparities.len() != num_scales {
        return Err(ObjectiveError::Invalid {
            field: "LossInputs.disparities".into(),
            message: format!(
                "expected one disparity per scale (num_scales = {num_scales}), got {}",
                disparities.len()
            ),
        });
    }
    for (i, s) in sources.iter().enumerate() {
        expect_shape(format!("LossInputs.sources[{i}]"), &[b, c, h, w], &s.dims())?;
    }
    for (i, d) in disparities.iter().enumerate() {
        let [db, dc, dh, dw] = d.dims();
        if db != b || dc != 1 || dh == 0 || dw == 0 {
            return Err(ObjectiveError::Shape {
                field: format!("LossInputs.disparities[{i}]"),
                expected: format!("[{b}, 1, h, w]"),
                got: d.dims().to_vec(),
            });
        }
        if let Some(pyramid) = target_pyramid {
            let p = pyramid.get(i).ok_or_else(|| ObjectiveError::Invalid {
                field: "LossInputs.target_pyramid".into(),
                message: format!("has {} levels, need {num_scales}", pyramid.len()),
            })?;
            expect_shape(
                format!("LossInputs.target_pyramid[{i}]"),
                &[b, c, dh, dw],
                &p.dims(),
            )?;
        }
    }
    expect_shape("LossInputs.k", &[b, 4, 4], &k.dims())?;
    expect_shape("LossInputs.inv_k", &[b, 4, 4], &inv_k.dims())?;
    for (i, t) in transforms.iter().enumerate() {
        expect_shape(format!("LossInputs.transforms[{i}]"), &[b, 4, 4], &t.dims())?;
    }
    Ok(())
}
