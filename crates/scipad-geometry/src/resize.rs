//! Bilinear resizing that carries correct gradients on every backend.
//!
//! # Why not `burn::tensor::module::interpolate`
//! burn 0.22's bilinear `interpolate` has no backward pass on the JIT backends (cpu, cuda):
//! they fail with "Bilinear interpolation backward is not supported by JIT backend". Bilinear
//! resizing is linear and separable, so it can be written as two matrix products,
//!
//! ```text
//! out[b, c] = Ry · x[b, c] · Rxᵀ        Ry: [out_h, in_h], Rx: [out_w, in_w]
//! ```
//!
//! where each row of `Ry` / `Rx` holds the (at most two) interpolation weights of one output
//! row / column. Matrix products have a backward on every backend, so the gradient is correct
//! everywhere. The matrices are built on the host (and cached per `(in, out, align_corners)`)
//! and uploaded to the input's device at each call. Upsampling by an integer factor with
//! `align_corners = false` (the loss's disparities) skips the matrices: each output sample is
//! a blend of two shifted copies of the input, the same weights in plain f32 (a GPU matmul
//! would read its f32 operands as TF32, a 10-bit mantissa) and O(output) work.
//!
//! # Conventions (identical to PyTorch's `F.interpolate(mode="bilinear", antialias=False)`
//! with an explicit output size)
//! - `align_corners = false` (PyTorch's default, half-pixel centres): output pixel `d` samples
//!   the input at `src = (d + 0.5) · in / out − 0.5`, clamped below at 0; the upper neighbour
//!   is clamped at `in − 1`.
//! - `align_corners = true` (corner-aligned; burn's `InterpolateOptions` default): `src = d ·
//!   (in − 1) / (out − 1)`, and `src = 0` when `out == 1`.
//! - Downsampling does not low-pass filter: like PyTorch without antialias it just samples
//!   the two nearest input pixels. (For ×0.5 on even sizes with `align_corners = false` this
//!   is exactly 2×2 average pooling.)
//!
//! # API note for callers
//! - [`resize_bilinear`]`(x: Tensor<4>, [out_h, out_w], align_corners) -> Result<Tensor<4>,
//!   ResizeError>`: `x` is `[batch, channels, in_h, in_w]`; works on and off autodiff devices.
//! - [`interpolation_matrix`]`(in, out, align_corners) -> Vec<f32>`: the row-major
//!   `[out, in]` weight matrix, for tests or other separable uses.
//! - State the convention at each call site: the loss upsamples disparities with `false`
//!   (Monodepth2's `F.interpolate` default), SCIPaD's point-cloud resize uses `true`.

use std::collections::HashMap;
use std::fmt;
use std::sync::{Arc, Mutex, OnceLock};

use burn::prelude::*;

/// Why a resize was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ResizeError {
    /// An input or output spatial size is zero.
    ZeroSize {
        /// Input `[height, width]`.
        input: [usize; 2],
        /// Requested output `[height, width]`.
        output: [usize; 2],
    },
}

impl fmt::Display for ResizeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ResizeError::ZeroSize { input, output } => write!(
                f,
                "bilinear resize: sizes must be non-zero, got input {}x{} -> output {}x{}",
                input[0], input[1], output[0], output[1]
            ),
        }
    }
}

impl std::error::Error for ResizeError {}

/// Key of the host-side matrix cache: (input size, output size, align_corners).
type MatrixKey = (usize, usize, bool);

fn matrix_cache() -> &'static Mutex<HashMap<MatrixKey, Arc<Vec<f32>>>> {
    static CACHE: OnceLock<Mutex<HashMap<MatrixKey, Arc<Vec<f32>>>>> = OnceLock::new();
    CACHE.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The source coordinate (in input pixels) sampled by output pixel `dst`, PyTorch's rule.
fn source_coordinate(dst: usize, input: usize, output: usize, align_corners: bool) -> f64 {
    if align_corners {
        if output > 1 {
            dst as f64 * (input as f64 - 1.0) / (output as f64 - 1.0)
        } else {
            0.0
        }
    } else {
        let scale = input as f64 / output as f64;
        ((dst as f64 + 0.5) * scale - 0.5).max(0.0)
    }
}

/// The 1-D bilinear interpolation matrix, row-major `[output, input]`.
///
/// Row `d` holds the weights with which output sample `d` combines the input samples: at most
/// two non-zero entries, summing to 1. Results are cached, so repeated calls are cheap.
///
/// # Panics
/// Never for non-zero sizes; with `input == 0` or `output == 0` it returns an empty matrix.
pub fn interpolation_matrix(input: usize, output: usize, align_corners: bool) -> Vec<f32> {
    cached_matrix(input, output, align_corners).as_ref().clone()
}

fn cached_matrix(input: usize, output: usize, align_corners: bool) -> Arc<Vec<f32>> {
    let key = (input, output, align_corners);
    // A poisoned lock only means another thread panicked while inserting; the map itself
    // holds complete entries, so keep using it.
    let mut cache = matrix_cache().lock().unwrap_or_else(|e| e.into_inner());
    cache
        .entry(key)
        .or_insert_with(|| Arc::new(build_matrix(input, output, align_corners)))
        .clone()
}

fn build_matrix(input: usize, output: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0.0f64; input * output];
    if input == 0 {
        return Vec::new();
    }
    for d in 0..output {
        let src = source_coordinate(d, input, output, align_corners);
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let lambda = (src - i0 as f64).clamp(0.0, 1.0);
        m[d * input + i0] += 1.0 - lambda;
        m[d * input + i1] += lambda;
    }
    m.into_iter().map(|v| v as f32).collect()
}

/// Bilinear resize of a batch of images to `[out_h, out_w]`, differentiable on every backend.
///
/// `align_corners` must be chosen explicitly: `false` = half-pixel centres (PyTorch's
/// default), `true` = corner pixels aligned (burn's `InterpolateOptions` default). See the
/// module docs for the exact sampling rule. An axis whose size does not change with
/// `align_corners = false` (or with `true`) is the identity and is skipped.
///
/// # Shapes
/// - `x`: `[batch, channels, in_h, in_w]`
/// - returns `[batch, channels, out_h, out_w]`
///
/// # Errors
/// [`ResizeError::ZeroSize`] if any input or output spatial size is zero.
pub fn resize_bilinear(
    x: Tensor<4>,
    output_size: [usize; 2],
    align_corners: bool,
) -> Result<Tensor<4>, ResizeError> {
    let [batch, channels, in_h, in_w] = x.dims();
    let [out_h, out_w] = output_size;
    if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 {
        return Err(ResizeError::ZeroSize {
            input: [in_h, in_w],
            output: output_size,
        });
    }
    // Integer-factor upsampling with half-pixel centres (the loss's disparities: ×2, ×4, ×8)
    // as per-phase blends of shifted copies: plain f32 (GPU matmuls read f32 as TF32), and
    // two reads per output sample instead of a dense row of `in` weights.
    let integer = |input: usize, output: usize| {
        !align_corners && output > input && output.is_multiple_of(input)
    };
    if integer(in_h, out_h) || integer(in_w, out_w) {
        let x = if integer(in_w, out_w) {
            upsample_integer(x, 3, out_w / in_w)
        } else {
            x
        };
        let x = if integer(in_h, out_h) {
            upsample_integer(x, 2, out_h / in_h)
        } else {
            x
        };
        // Any axis left over (not an integer upsampling) goes through the matrices.
        return resize_bilinear(x, output_size, align_corners);
    }

    let device = x.device();
    let n = batch * channels;

    // Width: x · Rxᵀ as one 2-D product over all rows of all images.
    let x = if in_w == out_w {
        x.reshape([n, in_h, in_w])
    } else {
        let rx_t = matrix_tensor(in_w, out_w, align_corners, &device).transpose(); // [in_w, out_w]
        x.reshape([n * in_h, in_w]) // [n·in_h, in_w]
            .matmul(rx_t) // [n·in_h, out_w]
            .reshape([n, in_h, out_w])
    };

    // Height: Ry · x, done as (xᵀ · Ryᵀ)ᵀ so that it is again one 2-D product.
    let x = if in_h == out_h {
        x
    } else {
        let ry_t = matrix_tensor(in_h, out_h, align_corners, &device).transpose(); // [in_h, out_h]
        x.swap_dims(1, 2) // [n, out_w, in_h]
            .reshape([n * out_w, in_h])
            .matmul(ry_t) // [n·out_w, out_h]
            .reshape([n, out_w, out_h])
            .swap_dims(1, 2) // [n, out_h, out_w]
    };

    Ok(x.reshape([batch, channels, out_h, out_w]))
}

/// Upsampling by an integer `factor` along `dim` (2 = height, 3 = width) with half-pixel
/// centres, exactly PyTorch's rule (and [`interpolation_matrix`]'s weights): output sample
/// `i · factor + r` reads `src = i + δ_r` with `δ_r = (r + 0.5) / factor − 0.5`, i.e. blends
/// input `i` with its left (`δ_r < 0`) or right neighbour, edges clamped (replicated).
fn upsample_integer(x: Tensor<4>, dim: usize, factor: usize) -> Tensor<4> {
    let mut dims = x.dims();
    let n = dims[dim];
    let padded = Tensor::cat(
        vec![
            x.clone().narrow(dim, 0, 1),
            x.clone(),
            x.narrow(dim, n - 1, 1),
        ],
        dim,
    ); // n + 2 along dim
    let left = padded.clone().narrow(dim, 0, n); // input i − 1
    let centre = padded.clone().narrow(dim, 1, n); // input i
    let right = padded.narrow(dim, 2, n); // input i + 1
    let phases: Vec<Tensor<5>> = (0..factor)
        .map(|r| {
            let delta = (r as f64 + 0.5) / factor as f64 - 0.5;
            let (a, b, lambda) = if delta < 0.0 {
                (&left, &centre, 1.0 + delta)
            } else {
                (&centre, &right, delta)
            };
            // The weights as f32, like the matrix entries.
            let (wa, wb) = ((1.0 - lambda) as f32, lambda as f32);
            (a.clone().mul_scalar(wa) + b.clone().mul_scalar(wb)).unsqueeze_dim::<5>(dim + 1)
        })
        .collect();
    dims[dim] = n * factor;
    Tensor::cat(phases, dim + 1).reshape(dims) // [.., n, factor, ..] -> [.., n · factor, ..]
}

/// The `[output, input]` interpolation matrix as a (constant) tensor on `device`.
fn matrix_tensor(input: usize, output: usize, align_corners: bool, device: &Device) -> Tensor<2> {
    let m = cached_matrix(input, output, align_corners);
    Tensor::<2>::from_data(TensorData::new(m.as_ref().clone(), [output, input]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_sum_to_one_and_have_at_most_two_weights() {
        for &(i, o) in &[(4, 8), (8, 4), (8, 3), (5, 5), (1, 4), (4, 1), (7, 13)] {
            for align in [false, true] {
                let m = interpolation_matrix(i, o, align);
                for d in 0..o {
                    let row = &m[d * i..(d + 1) * i];
                    let sum: f32 = row.iter().sum();
                    assert!(
                        (sum - 1.0).abs() < 1e-6,
                        "{i}->{o} align {align} row {d}: {sum}"
                    );
                    assert!(row.iter().filter(|w| **w != 0.0).count() <= 2);
                }
            }
        }
    }

    #[test]
    fn same_size_without_alignment_is_identity() {
        let m = interpolation_matrix(5, 5, false);
        for r in 0..5 {
            for c in 0..5 {
                assert_eq!(m[r * 5 + c], if r == c { 1.0 } else { 0.0 });
            }
        }
    }
}
