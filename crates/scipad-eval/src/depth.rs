//! Depth metrics: Monodepth2's `evaluate_depth.py` (`compute_errors` and the per-image
//! median scaling of monocular predictions).
//!
//! Per image: keep pixels with `min_depth < gt < max_depth` (1e-3 and 80 m) inside the mask,
//! multiply the prediction by `median(gt) / median(pred)` over those pixels (monocular
//! models have no scale), clamp it to `[min_depth, max_depth]`, compute the errors; the
//! reported numbers are the means over images. Sums are accumulated in f64; the δ thresholds
//! compare `max(gt / pred, pred / gt)` computed in `f32`, as NumPy does on `float32` arrays,
//! so a pixel on a threshold falls on the same side as in the reference script.
//!
//! The whole-split protocols (Eigen crop, improved ground truth, Make3D) are in
//! [`crate::protocol`]; [`DepthImage`] is the map type they share.

use serde::{Deserialize, Serialize};

/// Monodepth2's evaluation depth range, in metres.
pub const MIN_EVAL_DEPTH: f32 = 1e-3;
/// Monodepth2's evaluation depth cap, in metres.
pub const MAX_EVAL_DEPTH: f32 = 80.0;

/// The seven standard depth errors of one image or the mean over many.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthErrors {
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub rmse_log: f64,
    /// Fraction with `max(gt / pred, pred / gt) < 1.25`.
    pub a1: f64,
    /// ... `< 1.25²`.
    pub a2: f64,
    /// ... `< 1.25³`.
    pub a3: f64,
}

/// A row-major `height × width` map of `f32` (depth in metres, or disparity).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthImage {
    pub height: usize,
    pub width: usize,
    pub data: Vec<f32>,
}

impl DepthImage {
    /// # Panics
    /// If `data.len() != height * width`.
    pub fn new(height: usize, width: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            height * width,
            "{height}x{width} map with {} values",
            data.len()
        );
        DepthImage {
            height,
            width,
            data,
        }
    }

    pub fn get(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.width + col]
    }
}

/// Why a depth map or a split could not be evaluated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DepthEvalError {
    #[error("prediction has {pred} pixels but the ground truth has {gt}")]
    SizeMismatch { pred: usize, gt: usize },
    #[error("no ground-truth pixel lies inside ({min}, {max}) m")]
    NoValidPixels { min: f32, max: f32 },
    #[error("the prediction is not positive on the valid pixels (median {median})")]
    NonPositivePrediction { median: f64 },
    #[error("{pred} predictions but {gt} ground-truth maps")]
    CountMismatch { pred: usize, gt: usize },
    #[error("image {index}: {what}")]
    BadImage { index: usize, what: String },
    #[error("image {index}: prediction is {value} at row {row}, column {col}")]
    NonFinitePrediction {
        index: usize,
        row: usize,
        col: usize,
        value: f32,
    },
    #[error("image {index}: no ground-truth pixel is valid under the {protocol} protocol")]
    EmptyMask { index: usize, protocol: String },
}

/// `compute_errors(gt, pred)` over paired depths (both already masked, both > 0).
pub fn compute_errors(gt: &[f32], pred: &[f32]) -> DepthErrors {
    let n = gt.len().min(pred.len());
    if n == 0 {
        return DepthErrors::default();
    }
    let (mut a1, mut a2, mut a3) = (0usize, 0usize, 0usize);
    let (mut abs_rel, mut sq_rel, mut se, mut se_log) = (0f64, 0f64, 0f64, 0f64);
    for (&g, &p) in gt.iter().zip(pred) {
        let thresh = (g / p).max(p / g);
        a1 += (thresh < 1.25) as usize;
        a2 += (thresh < 1.5625) as usize;
        a3 += (thresh < 1.953125) as usize;
        let (g, p) = (g as f64, p as f64);
        let d = g - p;
        abs_rel += d.abs() / g;
        sq_rel += d * d / g;
        se += d * d;
        let dl = g.ln() - p.ln();
        se_log += dl * dl;
    }
    let n = n as f64;
    DepthErrors {
        abs_rel: abs_rel / n,
        sq_rel: sq_rel / n,
        rmse: (se / n).sqrt(),
        rmse_log: (se_log / n).sqrt(),
        a1: a1 as f64 / n,
        a2: a2 as f64 / n,
        a3: a3 as f64 / n,
    }
}

/// NumPy's `np.median`: the mean of the two middle values for an even count.
pub fn median(values: &mut [f32]) -> f64 {
    assert!(!values.is_empty(), "median of nothing");
    values.sort_unstable_by(|a, b| a.total_cmp(b));
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2] as f64
    } else {
        (values[n / 2 - 1] as f64 + values[n / 2] as f64) / 2.0
    }
}

/// One image, Monodepth2's way: range mask (`min < gt < max`, and `mask` where given),
/// median scaling if `median_scaling`, clamp, errors. Returns the errors and the scale used.
///
/// # Errors
/// Sizes that differ, no valid pixel, or a prediction whose median is not positive.
pub fn evaluate_depth_map(
    pred: &[f32],
    gt: &[f32],
    mask: Option<&[bool]>,
    median_scaling: bool,
) -> Result<(DepthErrors, f64), DepthEvalError> {
    if pred.len() != gt.len() || mask.is_some_and(|m| m.len() != gt.len()) {
        return Err(DepthEvalError::SizeMismatch {
            pred: pred.len(),
            gt: gt.len(),
        });
    }
    let (mut g, mut p) = (Vec::new(), Vec::new());
    for i in 0..gt.len() {
        let inside = gt[i] > MIN_EVAL_DEPTH && gt[i] < MAX_EVAL_DEPTH;
        if inside && mask.is_none_or(|m| m[i]) {
            g.push(gt[i]);
            p.push(pred[i]);
        }
    }
    if g.is_empty() {
        return Err(DepthEvalError::NoValidPixels {
            min: MIN_EVAL_DEPTH,
            max: MAX_EVAL_DEPTH,
        });
    }
    let ratio = if median_scaling {
        let med_pred = median(&mut p.clone());
        if med_pred <= 0.0 || !med_pred.is_finite() {
            return Err(DepthEvalError::NonPositivePrediction { median: med_pred });
        }
        median(&mut g.clone()) / med_pred
    } else {
        1.0
    };
    for v in &mut p {
        *v = ((*v as f64 * ratio) as f32).clamp(MIN_EVAL_DEPTH, MAX_EVAL_DEPTH);
    }
    Ok((compute_errors(&g, &p), ratio))
}

/// Mean of per-image errors (Monodepth2 averages images, not pixels).
pub fn mean_errors(per_image: &[DepthErrors]) -> DepthErrors {
    let n = per_image.len().max(1) as f64;
    let mut m = DepthErrors::default();
    for e in per_image {
        m.abs_rel += e.abs_rel / n;
        m.sq_rel += e.sq_rel / n;
        m.rmse += e.rmse / n;
        m.rmse_log += e.rmse_log / n;
        m.a1 += e.a1 / n;
        m.a2 += e.a2 / n;
        m.a3 += e.a3 / n;
    }
    m
}
