//! ManyDepth's cost volume: the current frame's H/4 features against a previous frame's
//! features warped into the current view at every depth hypothesis.
//!
//! Reproduces `ResnetEncoderMatching.match_features` and `compute_confidence_mask` of
//! nianticlabs/manydepth `manydepth/networks/resnet_encoder.py` (commit a36212b, lines
//! 157-236 and 258-265; identical in fengyi233/SCIPaD `networks/resnet_encoder.py:123-229`):
//!
//! 1. Every pixel of the current map is back-projected at each hypothesis depth `d` with
//!    `K⁻¹` (at H/4), moved with the relative pose `T` (current → lookup camera) and
//!    projected with `K` (`BackprojectDepth` / `Project3D` with batch = bins, lines 113-118,
//!    182, 194).
//! 2. The lookup features are sampled there: bilinear, **zero** padding, `align_corners =
//!    True` (line 195-196).
//! 3. The cost is the L1 difference averaged over channels, `mean_c |warped − current|`
//!    (line 215), times an edge mask: the projected point must land at least 2 pixels inside
//!    the lookup map (`2 <= x <= w − 2`, `2 <= y <= h − 2` in pixels of the map, lines
//!    202-208) and the current pixel must lie in rows and columns `2 .. size − 2` (lines
//!    211-213), because ResNet's zero padding corrupts the borders.
//! 4. Over lookup frames the costs are summed and divided by the number of non-zero
//!    contributions + 1e-7 (lines 219-222).
//! 5. A hypothesis that got no cost (exactly 0: masked, or a missing frame) is set to the
//!    pixel's largest cost (`set_missing_to_max`, lines 226-229).
//! 6. The confidence mask is 1 where **every** hypothesis was observed (lines 258-265,
//!    290-291); the volume handed to the encoder is multiplied by it (line 300).
//! 7. The lowest-cost hypothesis (zeros counted as 100, lines 294-297) gives the matching
//!    depth, which ManyDepth compares with the teacher for its consistency mask.
//!
//! A zero pose (ManyDepth's "missing frame" and its zero-cost-volume augmentation) needs no
//! special case: it projects every point to pixel (0, 0), which the edge mask rejects, so the
//! volume and the confidence are zero exactly as the released code's skip makes them.
//!
//! Nothing here carries gradients (the released code runs it under `torch.no_grad()`, line
//! 276); [`crate::manydepth::ManyDepthNet`] calls it on detached tensors.

use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Int, Tensor, TensorData};
use scipad_geometry::camera::{BackprojectDepth, Project3D};

use super::ManyDepthError;

/// Pixels of the feature map ignored at each border (ManyDepth `resnet_encoder.py:206-212`).
pub const BORDER: usize = 2;
/// Added to the observation count before dividing (ManyDepth `resnet_encoder.py:222`).
pub const COUNT_EPS: f64 = 1e-7;
/// Cost a zero entry counts as when looking for the lowest cost (`resnet_encoder.py:295`).
pub const ZERO_COST_STAND_IN: f32 = 100.0;

/// One frame to match against: its features and the pose taking current-camera points into
/// its camera (Monodepth2's `cam_T_cam`; ManyDepth's `relative_pose`).
#[derive(Debug, Clone)]
pub struct Lookup {
    /// Features of the lookup frame, `[B, C, h, w]`, same layer as the current features.
    pub features: Tensor<4>,
    /// `[B, 4, 4]`; all zeros marks the frame as missing for that sample.
    pub pose: Tensor<3>,
}

/// The matching result of a batch.
#[derive(Debug, Clone)]
pub struct CostVolume {
    /// The cost per hypothesis, missing entries set to the pixel's maximum, zero where the
    /// confidence is 0: `[B, D, h, w]` (what the encoder concatenates to its features).
    pub volume: Tensor<4>,
    /// 1 where every hypothesis was observed, else 0: `[B, 1, h, w]`.
    pub confidence: Tensor<4>,
    /// Depth of the lowest-cost hypothesis (ManyDepth's `1 / lowest_cost`), `[B, 1, h, w]`.
    pub matching_depth: Tensor<4>,
}

/// Builds the cost volume of `current` against `lookups` at the depths `bins`.
///
/// # Shapes
/// - `current`: `[B, C, h, w]`; each lookup's features `[B, C, h, w]`, pose `[B, 4, 4]`
/// - `k`, `inv_k`: `[B, 4, 4]`, intrinsics **at the feature resolution** (H/4)
/// - `bins`: `D` depths, near to far
/// - returns [`CostVolume`]
///
/// # Errors
/// [`ManyDepthError::Shape`] naming the argument that does not fit; no bins; a map smaller
/// than 5×5 (nothing would survive the border masks).
pub fn build_cost_volume(
    current: Tensor<4>,
    lookups: &[Lookup],
    k: Tensor<3>,
    inv_k: Tensor<3>,
    bins: &[f32],
) -> Result<CostVolume, ManyDepthError> {
    let [b, c, h, w] = current.dims();
    let shape_err = |field: &str, expected: String, got: &[usize]| ManyDepthError::Shape {
        field: field.to_string(),
        expected,
        got: got.to_vec(),
    };
    if bins.is_empty() {
        return Err(ManyDepthError::Invalid(
            "the cost volume needs at least one depth bin".into(),
        ));
    }
    if h <= 2 * BORDER || w <= 2 * BORDER {
        return Err(shape_err(
            "cost volume features",
            format!("[B, C, h, w] with h, w > {}", 2 * BORDER),
            &current.dims(),
        ));
    }
    for (name, m) in [("cost volume k", &k), ("cost volume inv_k", &inv_k)] {
        if m.dims() != [b, 4, 4] {
            return Err(shape_err(name, format!("[{b}, 4, 4]"), &m.dims()));
        }
    }
    for (i, l) in lookups.iter().enumerate() {
        if l.features.dims() != [b, c, h, w] {
            return Err(shape_err(
                &format!("cost volume lookups[{i}].features"),
                format!("[{b}, {c}, {h}, {w}]"),
                &l.features.dims(),
            ));
        }
        if l.pose.dims() != [b, 4, 4] {
            return Err(shape_err(
                &format!("cost volume lookups[{i}].pose"),
                format!("[{b}, 4, 4]"),
                &l.pose.dims(),
            ));
        }
    }

    let device = current.device();
    let d = bins.len();
    let bins_t = Tensor::<1>::from_data(TensorData::new(bins.to_vec(), [d]), &device);
    // Every hypothesis as a constant depth map: ManyDepth's `warp_depths`, [D, 1, h, w].
    let warp_depths = bins_t.clone().reshape([d, 1, 1, 1]).expand([d, 1, h, w]);
    let backproject = BackprojectDepth::new(h, w);
    let project = Project3D::new(h, w);
    // Rows and columns BORDER .. size - BORDER of the current map: [1, 1, h, w].
    let mut interior = vec![0.0f32; h * w];
    for y in BORDER..h - BORDER {
        for x in BORDER..w - BORDER {
            interior[y * w + x] = 1.0;
        }
    }
    let current_mask = Tensor::<4>::from_data(TensorData::new(interior, [1, 1, h, w]), &device);
    let sample = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Zeros)
        .with_align_corners(true);
    let (wm1, hm1) = ((w - 1) as f64, (h - 1) as f64);
    let (x_max, y_max) = ((w - BORDER) as f64, (h - BORDER) as f64);

    let mut volumes = Vec::with_capacity(b);
    let mut confidences = Vec::with_capacity(b);
    let mut matching = Vec::with_capacity(b);
    // One sample at a time, as the released code does: the warped volume is D × C × h × w.
    for i in 0..b {
        let inv_k_i = inv_k.clone().slice([i..i + 1]).repeat_dim(0, d); // [D, 4, 4]
        let k_i = k.clone().slice([i..i + 1]).repeat_dim(0, d); // [D, 4, 4]
        let points = backproject
            .forward(warp_depths.clone(), inv_k_i)
            .map_err(ManyDepthError::Camera)?; // [D, 4, hw]
        let current_i = current.clone().slice([i..i + 1]).expand([d, c, h, w]); // [D, C, h, w]
        let mut cost = Tensor::<4>::zeros([d, 1, h, w], &device);
        let mut counts = Tensor::<4>::zeros([d, 1, h, w], &device);
        for lookup in lookups {
            let pose = lookup.pose.clone().slice([i..i + 1]).repeat_dim(0, d); // [D, 4, 4]
            let pix = project
                .forward(points.clone(), k_i.clone(), pose)
                .map_err(ManyDepthError::Camera)?; // [D, h, w, 2]
            let feats = lookup
                .features
                .clone()
                .slice([i..i + 1])
                .expand([d, c, h, w]);
            let warped = feats.grid_sample_2d(pix.clone(), sample.clone()); // [D, C, h, w]
                                                                            // Back to pixels of the map, as `(g / 2 + 0.5) · (size − 1)`.
            let x = pix
                .clone()
                .slice([0..d, 0..h, 0..w, 0..1])
                .div_scalar(2.0)
                .add_scalar(0.5)
                .mul_scalar(wm1);
            let y = pix
                .slice([0..d, 0..h, 0..w, 1..2])
                .div_scalar(2.0)
                .add_scalar(0.5)
                .mul_scalar(hm1);
            let inside = x
                .clone()
                .greater_equal_elem(BORDER as f64)
                .float()
                .mul(x.lower_equal_elem(x_max).float())
                .mul(y.clone().greater_equal_elem(BORDER as f64).float())
                .mul(y.lower_equal_elem(y_max).float())
                .reshape([d, 1, h, w]); // [D, 1, h, w]
            let edge_mask = inside * current_mask.clone();
            let diffs = (warped - current_i.clone()).abs().mean_dim(1) * edge_mask; // [D, 1, h, w]
            counts = counts + diffs.clone().greater_elem(0.0).float();
            cost = cost + diffs;
        }
        let cost = cost / counts.add_scalar(COUNT_EPS);
        let missing = cost.clone().equal_elem(0.0).float(); // [D, 1, h, w]
        let max_cost = cost.clone().max_dim(0); // [1, 1, h, w]
        let observed = missing.clone().neg().add_scalar(1.0);
        let cost = cost * observed.clone() + max_cost.expand([d, 1, h, w]) * missing;
        let confidence = (cost.clone() * observed)
            .greater_elem(0.0)
            .float()
            .sum_dim(0)
            .equal_elem(d as f32)
            .float(); // [1, 1, h, w]
        let lowest: Tensor<4, Int> = cost
            .clone()
            .mask_fill(cost.clone().equal_elem(0.0), ZERO_COST_STAND_IN)
            .argmin(0); // [1, 1, h, w]
        let depth = bins_t
            .clone()
            .select(0, lowest.reshape([h * w]))
            .reshape([1, 1, h, w]);
        volumes.push(cost.reshape([1, d, h, w]) * confidence.clone());
        confidences.push(confidence);
        matching.push(depth);
    }
    Ok(CostVolume {
        volume: Tensor::cat(volumes, 0),
        confidence: Tensor::cat(confidences, 0),
        matching_depth: Tensor::cat(matching, 0),
    })
}
