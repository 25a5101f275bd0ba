//! CAFFE, the confidence-aware feature flow estimator (paper eq. 1-5).
//!
//! For every target pixel, the affinity with the reference features in a `d x d` window
//! centred on the same pixel is the dot product of the L2-normalised channel vectors (a cosine
//! similarity); reference pixels outside the image count as zero vectors, so their affinity is
//! 0 (the released code's zero-padded `unfold`). A softmax over the window turns affinities
//! into probabilities, the 2D soft-argmax of those probabilities is the feature flow, and the
//! confidence is `max affinity x max probability`.
//!
//! # Conventions
//! - Flow channels are `(dy, dx)` = (row, column), in feature pixels, relative to the window
//!   centre: a reference that is the target shifted right by one pixel
//!   (`reference[y, x] = target[y, x - 1]`) gives `dx > 0`.
//! - Window offsets run row-major: index `ky * d + kx` is the offset `(ky - r, kx - r)` with
//!   `r = d / 2`, exactly `torch.meshgrid(arange(d), arange(d), indexing="ij") - d // 2` and
//!   `F.unfold`'s kernel order in the released code.
//! - Temperature `tau` divides the affinities inside the softmax only; the confidence uses the
//!   raw maximum affinity. With `tau = 1` (the paper) cosine similarities lie in [-1, 1], so
//!   the probabilities can differ by at most a factor e^2: the soft-argmax is strongly pulled
//!   towards the window centre and the confidence can never approach 1 (a unique perfect match
//!   in a 9x9 window of otherwise orthogonal features gets probability e / (e + 80) ~ 0.033).
//!
//! # Formulation
//! The affinity volume is computed with one zero-padded copy of the reference and `d^2` shifted
//! slices of it (multiply with the target, sum over channels). `unfold4d` would materialise a
//! `[B, C*d^2, H*W]` tensor (0.6 GB per sample at H/4 of 192x640 with 256 channels) and in
//! burn is a convolution with a one-hot `[C*d^2, C, d, d]` kernel; the shifted slices never
//! hold more than one `[B, C, H, W]` product at a time outside autodiff.

use burn::tensor::activation::softmax;
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor, TensorData};

use super::error::ScipadPoseError;

/// The smallest norm [`l2_normalize_channels`] divides by, as `torch.nn.functional.normalize`.
pub const NORMALIZE_EPS: f64 = 1e-12;

/// Options of [`caffe_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaffeOptions {
    /// Softmax temperature `tau`: probabilities are `softmax(A / tau)`. The paper uses 1.
    pub temperature: f64,
    /// L2-normalise target and reference over channels first (eq. 1). Off is the Table V
    /// ablation "w/o feature normalization": the affinity is then a raw dot product.
    pub normalize: bool,
}

impl Default for CaffeOptions {
    fn default() -> Self {
        Self {
            temperature: 1.0,
            normalize: true,
        }
    }
}

/// The output of CAFFE at one level.
#[derive(Debug, Clone)]
pub struct FeatureFlow {
    /// Soft-argmax flow `[B, 2, H, W]`, channels `(dy, dx)` in feature pixels relative to the
    /// window centre.
    pub flow: Tensor<4>,
    /// Confidence `[B, 1, H, W]`: max affinity x max softmax probability (eq. 5).
    pub confidence: Tensor<4>,
}

/// CAFFE with the paper's settings (temperature 1, normalised features).
///
/// # Shapes
/// - `target`, `reference`: `[B, C, H, W]` (same shape)
/// - output flow `[B, 2, H, W]`, confidence `[B, 1, H, W]`
///
/// # Errors
/// An even or zero `window`, or target and reference of different shapes.
pub fn caffe(
    target: Tensor<4>,
    reference: Tensor<4>,
    window: usize,
) -> Result<FeatureFlow, ScipadPoseError> {
    caffe_with(target, reference, window, &CaffeOptions::default())
}

/// CAFFE with explicit [`CaffeOptions`] (eq. 1-5).
///
/// # Shapes
/// - `target`, `reference`: `[B, C, H, W]` (same shape)
/// - output flow `[B, 2, H, W]`, confidence `[B, 1, H, W]`
///
/// # Errors
/// An even or zero `window`, a temperature that is not finite and positive, or target and
/// reference of different shapes.
pub fn caffe_with(
    target: Tensor<4>,
    reference: Tensor<4>,
    window: usize,
    options: &CaffeOptions,
) -> Result<FeatureFlow, ScipadPoseError> {
    if !(options.temperature.is_finite() && options.temperature > 0.0) {
        return Err(ScipadPoseError::BadTemperature {
            temperature: options.temperature,
        });
    }
    let (target, reference) = if options.normalize {
        (
            l2_normalize_channels(target),
            l2_normalize_channels(reference),
        )
    } else {
        (target, reference)
    };
    let affinity = window_affinity(target, reference, window)?; // [B, d*d, H, W]
    let device = affinity.device();

    let logits = if options.temperature == 1.0 {
        affinity.clone()
    } else {
        affinity.clone().div_scalar(options.temperature)
    };
    let prob = softmax(logits, 1); // [B, d*d, H, W]

    let [dy, dx] = window_offsets(window, &device); // each [1, d*d, 1, 1]
    let flow_y = (prob.clone() * dy).sum_dim(1); // [B, 1, H, W]
    let flow_x = (prob.clone() * dx).sum_dim(1); // [B, 1, H, W]
    let flow = Tensor::cat(vec![flow_y, flow_x], 1); // [B, 2, H, W]

    let confidence = affinity.max_dim(1) * prob.max_dim(1); // [B, 1, H, W]
    Ok(FeatureFlow { flow, confidence })
}

/// Divides every pixel's channel vector by its L2 norm (at least [`NORMALIZE_EPS`]), as
/// `torch.nn.functional.normalize(x, dim=1)`.
///
/// # Shapes
/// `[B, C, H, W]` -> `[B, C, H, W]`
pub fn l2_normalize_channels(x: Tensor<4>) -> Tensor<4> {
    // The floor under the square root, not after it: the same values, but where a pixel's
    // vector is all zero (common after a ReLU) sqrt's derivative at 0 would be infinite,
    // and times clamp's zero derivative NaN; torch's norm defines that derivative as 0.
    let norm = x
        .clone()
        .powi_scalar(2)
        .sum_dim(1) // [B, 1, H, W]
        .clamp_min(NORMALIZE_EPS * NORMALIZE_EPS)
        .sqrt();
    x / norm
}

/// The affinity volume (eq. 2): for every target pixel, the dot product of its channel vector
/// with each reference vector in the `window x window` neighbourhood around the same pixel,
/// zero where the neighbour lies outside the image. No normalisation is done here.
///
/// # Shapes
/// - `target`, `reference`: `[B, C, H, W]`
/// - output: `[B, d*d, H, W]`, window index `ky * d + kx` for offset `(ky - d/2, kx - d/2)`
///
/// # Errors
/// An even or zero `window`, or target and reference of different shapes.
pub fn window_affinity(
    target: Tensor<4>,
    reference: Tensor<4>,
    window: usize,
) -> Result<Tensor<4>, ScipadPoseError> {
    if window == 0 || window.is_multiple_of(2) {
        return Err(ScipadPoseError::BadWindow { window });
    }
    let [b, c, h, w] = target.dims();
    if reference.dims() != [b, c, h, w] {
        return Err(ScipadPoseError::ShapeMismatch {
            left: "target",
            left_shape: target.dims().to_vec(),
            right: "reference",
            right_shape: reference.dims().to_vec(),
        });
    }
    let r = window / 2;
    // Zeros outside the image: affinity 0 there, as the released zero-padded unfold.
    let padded = reference.pad([(r, r), (r, r)], PadMode::Constant(0.0)); // [B, C, H+2r, W+2r]
    let mut slices = Vec::with_capacity(window * window);
    for ky in 0..window {
        for kx in 0..window {
            let shifted = padded.clone().slice([0..b, 0..c, ky..ky + h, kx..kx + w]); // [B, C, H, W]
            slices.push((shifted * target.clone()).sum_dim(1)); // [B, 1, H, W]
        }
    }
    Ok(Tensor::cat(slices, 1)) // [B, d*d, H, W]
}

/// The window offsets `(dy, dx)` of the soft-argmax, relative to the window centre.
///
/// # Shapes
/// Two tensors `[1, d*d, 1, 1]`: row offsets `ky - d/2` and column offsets `kx - d/2` for
/// window index `ky * d + kx`.
pub fn window_offsets(window: usize, device: &Device) -> [Tensor<4>; 2] {
    let r = (window / 2) as f32;
    let n = window * window;
    let dy: Vec<f32> = (0..n).map(|i| (i / window) as f32 - r).collect();
    let dx: Vec<f32> = (0..n).map(|i| (i % window) as f32 - r).collect();
    let to_tensor =
        |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [n]), device).reshape([1, n, 1, 1]);
    [to_tensor(dy), to_tensor(dx)]
}
