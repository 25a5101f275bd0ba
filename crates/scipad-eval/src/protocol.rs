//! Whole-split depth evaluation as the reference scripts run it.
//!
//! **KITTI** (`nianticlabs/monodepth2`, `evaluate_depth.py`, `evaluate()`), per image `i`:
//! 1. `pred_disp = cv2.resize(pred_disps[i], (gt_w, gt_h))` ([`crate::resize`], bit-level
//!    OpenCV `INTER_LINEAR` on `float32`), `pred_depth = 1 / pred_disp` (`f32`);
//! 2. mask — [`Protocol::Eigen`] (`--eval_split eigen`): `1e-3 < gt < 80` inside the Garg
//!    crop [`eigen_crop`]; [`Protocol::Benchmark`] (`eigen_benchmark`, the improved ground
//!    truth): `gt > 0` only: Monodepth2 neither crops nor applies the depth range to the
//!    ground truth there (the prediction is still clamped below);
//! 3. `pred *= pred_depth_scale_factor` (1, or 5.4 for stereo models);
//! 4. median scaling unless disabled: `ratio = median(gt) / median(pred)` (`f32`, as NumPy
//!    computes it on `float32`), `pred *= ratio`;
//! 5. clamp `pred` to `[1e-3, 80]`; `compute_errors`.
//!
//! Errors are averaged over images; the ratios are summarised as Monodepth2 prints them,
//! `med = median(ratios)`, `std = np.std(ratios / med)`.
//!
//! **Make3D** ([`Protocol::Make3d`]): the script Godard posted for Monodepth2
//! (monodepth2 issue #89, also mrharicot/monodepth #189), see [`crate::make3d`] for the ground
//! truth crop. Per image: `depth = 1 / disp` at the prediction's resolution, resized to the
//! cropped 21×305 ground truth with `cv2.INTER_NEAREST`; mask `0 < gt < 70`; median
//! scaling (the script always applies it; switchable here); `pred[pred > 70] = 70` (no lower
//! clamp); Abs Rel, Sq Rel, RMSE and the log10 error. The script's fourth number, printed as
//! `rmse_log`, is `sqrt(mean((log10 gt - log10 pred)²))`: reported as `rmse_log10`, next to
//! the usual Make3D `log10 = mean |log10 gt - log10 pred|`.
//!
//! Images are evaluated in parallel (rayon); results do not depend on the thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::depth::{median, DepthEvalError, DepthImage, MAX_EVAL_DEPTH, MIN_EVAL_DEPTH};
use crate::resize::{resize_nearest, LinearResizer};

/// Make3D depth cap, in metres (Godard's script).
pub const MAKE3D_MAX_DEPTH: f32 = 70.0;

/// Which split's rules to evaluate with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// Eigen split, raw Velodyne ground truth, Garg crop, `1e-3 < gt < 80`.
    Eigen,
    /// `eigen_benchmark`: the improved (KITTI depth benchmark) ground truth, no crop, `gt > 0`.
    Benchmark,
    /// Make3D Test134, zero-shot: cropped 21×305 ground truth, `0 < gt < 70`.
    Make3d,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Eigen => "eigen",
            Protocol::Benchmark => "benchmark",
            Protocol::Make3d => "make3d",
        }
    }
}

impl std::fmt::Display for Protocol {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "eigen" => Ok(Protocol::Eigen),
            "benchmark" | "eigen_benchmark" | "improved" => Ok(Protocol::Benchmark),
            "make3d" => Ok(Protocol::Make3d),
            _ => Err(format!(
                "unknown depth protocol {s:?} (expected eigen, benchmark or make3d)"
            )),
        }
    }
}

/// Everything that changes how a split is scored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalOptions {
    pub protocol: Protocol,
    /// Per-image median scaling (monocular models); off for stereo / metric models.
    pub median_scaling: bool,
    /// Monodepth2's `--pred_depth_scale_factor` (5.4 for its stereo models), applied before
    /// median scaling.
    pub pred_depth_scale_factor: f32,
}

impl EvalOptions {
    pub fn new(protocol: Protocol, median_scaling: bool) -> Self {
        EvalOptions {
            protocol,
            median_scaling,
            pred_depth_scale_factor: 1.0,
        }
    }
}

/// The Garg/Eigen crop `[top, bottom, left, right]` (half-open rows `top..bottom`, columns
/// `left..right`), as Monodepth2 computes it: the products in `f64`, truncated by
/// `.astype(np.int32)`. For 375×1242: `[153, 371, 44, 1197]`.
pub fn eigen_crop(height: usize, width: usize) -> [usize; 4] {
    let (h, w) = (height as f64, width as f64);
    [
        (0.40810811 * h) as usize,
        (0.99189189 * h) as usize,
        (0.03594771 * w) as usize,
        (0.96405229 * w) as usize,
    ]
}

/// Errors of one image (or their means over a split).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    /// RMSE of natural logs (KITTI's `rmse_log`).
    pub rmse_log: f64,
    pub a1: f64,
    pub a2: f64,
    pub a3: f64,
    /// `mean |log10 gt - log10 pred|` (the Make3D `log10` error).
    pub log10: f64,
    /// `sqrt(mean((log10 gt - log10 pred)²))`, the fourth number of Godard's Make3D script.
    pub rmse_log10: f64,
}

/// `compute_errors` over paired depths, plus the log10 errors. Sums in `f64`; thresholds on
/// the `f32` ratio (see [`crate::depth`]).
pub fn compute_metrics(gt: &[f32], pred: &[f32]) -> DepthMetrics {
    let n = gt.len().min(pred.len());
    if n == 0 {
        return DepthMetrics::default();
    }
    let (mut a1, mut a2, mut a3) = (0usize, 0usize, 0usize);
    let mut s = [0f64; 6];
    for (&g, &p) in gt.iter().zip(pred) {
        let thresh = (g / p).max(p / g);
        a1 += (thresh < 1.25) as usize;
        a2 += (thresh < 1.5625) as usize;
        a3 += (thresh < 1.953125) as usize;
        let (g, p) = (g as f64, p as f64);
        let d = g - p;
        s[0] += d.abs() / g;
        s[1] += d * d / g;
        s[2] += d * d;
        // ln(g) - ln(p) as one logarithm of the (f64, near-exact) ratio; log10 from it.
        let dl = (g / p).ln();
        s[3] += dl * dl;
        let d10 = dl * std::f64::consts::LOG10_E;
        s[4] += d10.abs();
        s[5] += d10 * d10;
    }
    let n = n as f64;
    DepthMetrics {
        abs_rel: s[0] / n,
        sq_rel: s[1] / n,
        rmse: (s[2] / n).sqrt(),
        rmse_log: (s[3] / n).sqrt(),
        a1: a1 as f64 / n,
        a2: a2 as f64 / n,
        a3: a3 as f64 / n,
        log10: s[4] / n,
        rmse_log10: (s[5] / n).sqrt(),
    }
}

fn mean_metrics(all: &[DepthMetrics]) -> DepthMetrics {
    let n = all.len().max(1) as f64;
    let mut m = DepthMetrics::default();
    for e in all {
        m.abs_rel += e.abs_rel;
        m.sq_rel += e.sq_rel;
        m.rmse += e.rmse;
        m.rmse_log += e.rmse_log;
        m.a1 += e.a1;
        m.a2 += e.a2;
        m.a3 += e.a3;
        m.log10 += e.log10;
        m.rmse_log10 += e.rmse_log10;
    }
    for v in [
        &mut m.abs_rel,
        &mut m.sq_rel,
        &mut m.rmse,
        &mut m.rmse_log,
        &mut m.a1,
        &mut m.a2,
        &mut m.a3,
        &mut m.log10,
        &mut m.rmse_log10,
    ] {
        *v /= n;
    }
    m
}

/// One image's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageResult {
    pub index: usize,
    pub valid_pixels: usize,
    /// The median-scaling ratio, when median scaling is on.
    pub ratio: Option<f64>,
    pub metrics: DepthMetrics,
}

/// `med = median(ratios)`, `std = np.std(ratios / med)` (population).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RatioStats {
    pub median: f64,
    pub std: f64,
}

/// A scored split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthReport {
    pub options: EvalOptions,
    pub images: usize,
    /// Means over images.
    pub mean: DepthMetrics,
    pub ratios: Option<RatioStats>,
    pub per_image: Vec<ImageResult>,
}

/// Python's `"{: 8.3f}"`: a space for the sign of non-negative numbers, width 8.
fn py_space_8_3(v: f64) -> String {
    let s = if v.is_sign_negative() {
        format!("{v:.3}")
    } else {
        format!(" {v:.3}")
    };
    format!("{s:>8}")
}

impl DepthReport {
    /// The table as the reference script prints it (3 decimals). KITTI: Monodepth2's
    /// `abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3` with its LaTeX `&` row; Make3D:
    /// `abs_rel | sq_rel | rmse | log10 | rmse_log10`. Preceded by the scaling-ratio line
    /// when median scaling is on.
    pub fn format_table(&self) -> String {
        let mut out = String::new();
        if let Some(r) = &self.ratios {
            out.push_str(&format!(
                " Scaling ratios | med: {:0.3} | std: {:0.3}\n",
                r.median, r.std
            ));
        }
        let m = &self.mean;
        match self.options.protocol {
            Protocol::Eigen | Protocol::Benchmark => {
                out.push_str("\n  ");
                for h in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"] {
                    out.push_str(&format!("{h:>8} | "));
                }
                out.push('\n');
                for v in [m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3] {
                    out.push_str(&format!("&{}  ", py_space_8_3(v)));
                }
                out.push_str("\\\\\n");
            }
            Protocol::Make3d => {
                for h in ["abs_rel", "sq_rel", "rmse", "log10", "rmse_log10"] {
                    out.push_str(&format!("{h:>8} | "));
                }
                out.push('\n');
                for v in [m.abs_rel, m.sq_rel, m.rmse, m.log10, m.rmse_log10] {
                    out.push_str(&format!("{} , ", py_space_8_3(v)));
                }
                out.push('\n');
            }
        }
        out
    }

    /// The report as pretty JSON (options, means, ratio statistics, per-image results).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a report always serialises")
    }
}

/// NumPy's `np.median` on `float32`: the middle value, or `f32((a + b) / 2)`.
fn median_f32(values: &mut [f32]) -> f32 {
    let n = values.len();
    let mid = n / 2;
    let (_, &mut hi, _) = values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    if n % 2 == 1 {
        hi
    } else {
        let lo = values[..mid]
            .iter()
            .copied()
            .max_by(|a, b| a.total_cmp(b))
            .expect("two or more values");
        (lo + hi) / 2.0
    }
}

fn check_image(index: usize, im: &DepthImage, what: &str) -> Result<(), DepthEvalError> {
    if im.height == 0 || im.width == 0 || im.data.len() != im.height * im.width {
        return Err(DepthEvalError::BadImage {
            index,
            what: format!(
                "{what} is {}x{} with {} values",
                im.height,
                im.width,
                im.data.len()
            ),
        });
    }
    Ok(())
}

/// Score one image (`pred_disp`: a disparity map of any size; `gt`: metres).
///
/// # Errors
/// An empty or inconsistent map, a non-finite prediction, or no valid ground-truth pixel.
pub fn evaluate_image(
    index: usize,
    pred_disp: &DepthImage,
    gt: &DepthImage,
    opts: &EvalOptions,
) -> Result<ImageResult, DepthEvalError> {
    check_image(index, pred_disp, "the prediction")?;
    check_image(index, gt, "the ground truth")?;
    if let Some(k) = pred_disp.data.iter().position(|v| !v.is_finite()) {
        return Err(DepthEvalError::NonFinitePrediction {
            index,
            row: k / pred_disp.width,
            col: k % pred_disp.width,
            value: pred_disp.data[k],
        });
    }
    let (g, mut p) = match opts.protocol {
        Protocol::Eigen | Protocol::Benchmark => kitti_pairs(pred_disp, gt, opts.protocol),
        Protocol::Make3d => make3d_pairs(pred_disp, gt),
    };
    if g.is_empty() {
        return Err(DepthEvalError::EmptyMask {
            index,
            protocol: opts.protocol.name().to_string(),
        });
    }
    if opts.pred_depth_scale_factor != 1.0 {
        for v in &mut p {
            *v *= opts.pred_depth_scale_factor;
        }
    }
    let mut ratio = None;
    match opts.protocol {
        Protocol::Eigen | Protocol::Benchmark => {
            if opts.median_scaling {
                let r = median_f32(&mut g.clone()) / median_f32(&mut p.clone());
                for v in &mut p {
                    *v *= r;
                }
                ratio = Some(r as f64);
            }
            for v in &mut p {
                // `pred[pred < MIN] = MIN; pred[pred > MAX] = MAX` (NaN stays NaN, as there)
                *v = v.clamp(MIN_EVAL_DEPTH, MAX_EVAL_DEPTH);
            }
        }
        Protocol::Make3d => {
            if opts.median_scaling {
                // float64 ground truth in the script: the ratio is a float64.
                let r = median(&mut g.clone()) / median_f32(&mut p.clone()) as f64;
                for v in &mut p {
                    *v = (*v as f64 * r) as f32;
                }
                ratio = Some(r);
            }
            for v in &mut p {
                if *v > MAKE3D_MAX_DEPTH {
                    *v = MAKE3D_MAX_DEPTH;
                }
            }
        }
    }
    Ok(ImageResult {
        index,
        valid_pixels: g.len(),
        ratio,
        metrics: compute_metrics(&g, &p),
    })
}

/// Masked ground truth and `1 / resized disparity`, only at the valid pixels (the resize
/// is evaluated there alone, bit-identical to resizing the whole map).
fn kitti_pairs(pred: &DepthImage, gt: &DepthImage, protocol: Protocol) -> (Vec<f32>, Vec<f32>) {
    let (h, w) = (gt.height, gt.width);
    let rs = LinearResizer::new(pred.height, pred.width, h, w);
    let hrows = if rs.is_identity() {
        None
    } else {
        Some(rs.horizontal(&pred.data))
    };
    let [r0, r1, c0, c1] = match protocol {
        Protocol::Eigen => eigen_crop(h, w),
        _ => [0, h, 0, w],
    };
    let (mut g, mut p) = (Vec::new(), Vec::new());
    for r in r0.min(h)..r1.min(h) {
        let row = &gt.data[r * w..(r + 1) * w];
        for c in c0.min(w)..c1.min(w) {
            let v = row[c];
            let valid = match protocol {
                Protocol::Eigen => v > MIN_EVAL_DEPTH && v < MAX_EVAL_DEPTH,
                _ => v > 0.0,
            };
            if valid {
                let d = match &hrows {
                    Some(hr) => rs.sample(hr, r, c),
                    None => pred.data[r * w + c],
                };
                g.push(v);
                p.push(1.0 / d);
            }
        }
    }
    (g, p)
}

fn make3d_pairs(pred: &DepthImage, gt: &DepthImage) -> (Vec<f32>, Vec<f32>) {
    let depth: Vec<f32> = pred.data.iter().map(|d| 1.0 / d).collect();
    let depth = resize_nearest(&depth, pred.height, pred.width, gt.height, gt.width);
    let (mut g, mut p) = (Vec::new(), Vec::new());
    for (&v, &d) in gt.data.iter().zip(&depth) {
        if v > 0.0 && v < MAKE3D_MAX_DEPTH {
            g.push(v);
            p.push(d);
        }
    }
    (g, p)
}

/// Score a split: `pred_disp[i]` (disparities, any size) against `gt[i]` (metres).
///
/// # Errors
/// Different counts, or the first (lowest-index) image that fails [`evaluate_image`].
pub fn evaluate_depth_predictions(
    pred_disp: &[DepthImage],
    gt: &[DepthImage],
    protocol: Protocol,
    median_scaling: bool,
) -> Result<DepthReport, DepthEvalError> {
    evaluate_depth_predictions_with(pred_disp, gt, &EvalOptions::new(protocol, median_scaling))
}

/// [`evaluate_depth_predictions`] with every option.
pub fn evaluate_depth_predictions_with(
    pred_disp: &[DepthImage],
    gt: &[DepthImage],
    opts: &EvalOptions,
) -> Result<DepthReport, DepthEvalError> {
    if pred_disp.len() != gt.len() {
        return Err(DepthEvalError::CountMismatch {
            pred: pred_disp.len(),
            gt: gt.len(),
        });
    }
    let results: Vec<Result<ImageResult, DepthEvalError>> = pred_disp
        .par_iter()
        .zip(gt.par_iter())
        .enumerate()
        .map(|(i, (p, g))| evaluate_image(i, p, g, opts))
        .collect();
    let per_image = results.into_iter().collect::<Result<Vec<_>, _>>()?;
    let metrics: Vec<DepthMetrics> = per_image.iter().map(|r| r.metrics).collect();
    let ratios = if opts.median_scaling && !per_image.is_empty() {
        let rs: Vec<f64> = per_image.iter().filter_map(|r| r.ratio).collect();
        let med = {
            let mut v: Vec<f32> = rs.iter().map(|&r| r as f32).collect();
            median(&mut v)
        };
        let n = rs.len() as f64;
        let mean = rs.iter().map(|r| r / med).sum::<f64>() / n;
        let var = rs.iter().map(|r| (r / med - mean).powi(2)).sum::<f64>() / n;
        Some(RatioStats {
            median: med,
            std: var.sqrt(),
        })
    } else {
        None
    };
    Ok(DepthReport {
        options: *opts,
        images: per_image.len(),
        mean: mean_metrics(&metrics),
        ratios,
        per_image,
    })
}
