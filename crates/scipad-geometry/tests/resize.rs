//! Checks of `resize_bilinear`: PyTorch's values for both conventions, agreement with burn's
//! own (forward-only) bilinear `interpolate`, and gradients against finite differences.
#![allow(deprecated)] // Device::ndarray is deprecated in favour of flex, but users asked for it.

use burn::prelude::*;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::Distribution;
use scipad_geometry::resize::{interpolation_matrix, resize_bilinear, ResizeError};

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}: element {i}: {x} vs {y}");
    }
}

/// A 1-row image `[1, 1, 1, n]` holding `0, 1, …, n−1`.
fn ramp(n: usize, device: &Device) -> Tensor<4> {
    Tensor::<1, Int>::arange(0..n as i64, device)
        .float()
        .reshape([1, 1, 1, n])
}

/// Values of `torch.nn.functional.interpolate(torch.arange(n).view(1,1,1,n).float(),
/// size=(1, m), mode="bilinear", align_corners=…)`, worked out by hand from PyTorch's rule
/// (and matching what PyTorch prints).
#[test]
fn matches_pytorch_values_for_both_conventions() {
    let device = Device::flex();
    let cases: Vec<(usize, usize, bool, Vec<f32>)> = vec![
        // Upsampling ×2, half-pixel centres: the first sample clamps to 0, the last to 3.
        (
            4,
            8,
            false,
            vec![0.0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0],
        ),
        // Corner-aligned: src = d · 3/6.
        (4, 7, true, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]),
        // Downsampling ×0.5 without antialias: src = 2d + 0.5, the mean of two neighbours.
        (8, 4, false, vec![0.5, 2.5, 4.5, 6.5]),
        // Non-integer downsampling: src = (d + 0.5) · 8/3 − 0.5.
        (8, 3, false, vec![5.0 / 6.0, 3.5, 37.0 / 6.0]),
        // Corner-aligned downsampling: src = d · 7/2.
        (8, 3, true, vec![0.0, 3.5, 7.0]),
        // A single output sample: corner-aligned reads pixel 0, half-pixel the centre.
        (4, 1, true, vec![0.0]),
        (4, 1, false, vec![1.5]),
    ];
    for (n, m, align, expected) in cases {
        let out = resize_bilinear(ramp(n, &device), [1, m], align).unwrap();
        assert_eq!(out.dims(), [1, 1, 1, m]);
        assert_close(
            &values(out),
            &expected,
            1e-6,
            &format!("{n}->{m} align {align}"),
        );
        // The same along the height axis.
        let col = ramp(n, &device).reshape([1, 1, n, 1]);
        let out = resize_bilinear(col, [m, 1], align).unwrap();
        assert_close(
            &values(out),
            &expected,
            1e-6,
            &format!("rows {n}->{m} align {align}"),
        );
    }
}

#[test]
fn half_size_without_alignment_is_two_by_two_average_pooling() {
    let device = Device::flex();
    let x = Tensor::<4>::random([2, 3, 6, 8], Distribution::Default, &device);
    let pooled =
        burn::tensor::module::avg_pool2d(x.clone(), burn::tensor::ops::AvgPoolOptions::new([2, 2]));
    let resized = resize_bilinear(x, [3, 4], false).unwrap();
    assert_close(&values(resized), &values(pooled), 1e-6, "x0.5 vs avg pool");
}

/// burn's bilinear `interpolate` has a forward on flex; ours must agree with it in both
/// conventions, up and down, on non-square, multi-channel input.
#[test]
fn matches_burn_interpolate_forward() {
    let device = Device::flex();
    let x = Tensor::<4>::random([2, 3, 6, 10], Distribution::Default, &device);
    // [12, 20], [18, 30], [48, 80]: integer upsampling (the blend path); [24, 15]: integer
    // height, matrix width; the rest: the matrices.
    for &size in &[
        [12, 20],
        [18, 30],
        [48, 80],
        [24, 15],
        [9, 17],
        [3, 5],
        [4, 7],
        [6, 10],
        [13, 4],
    ] {
        for align in [false, true] {
            let ours = resize_bilinear(x.clone(), size, align).unwrap();
            let theirs = interpolate(
                x.clone(),
                InterpolateOptions::new(InterpolateMode::Bilinear)
                    .with_align_corners(align)
                    .with_output_size(size),
            );
            assert_eq!(ours.dims(), theirs.dims());
            assert_close(
                &values(ours),
                &values(theirs),
                1e-5,
                &format!("size {size:?} align {align}"),
            );
        }
    }
}

#[test]
fn same_result_on_ndarray_and_flex() {
    let data: Vec<f32> = (0..2 * 5 * 7)
        .map(|i| ((i * 37) % 11) as f32 / 11.0)
        .collect();
    let on = |device: Device| {
        let x = Tensor::<4>::from_data(TensorData::new(data.clone(), [1, 2, 5, 7]), &device);
        values(resize_bilinear(x, [8, 3], false).unwrap())
    };
    assert_close(
        &on(Device::flex()),
        &on(Device::ndarray()),
        1e-6,
        "flex vs ndarray",
    );
}

/// The gradient of `sum(resize(x) · w)` with respect to `x`, against central differences.
/// Resizing is linear, so central differences are exact up to rounding.
fn check_gradient(device: Device) {
    let ad = device.clone().autodiff();
    // 4x5 -> 7x3 through the matrices; 3x4 -> 12x8 through the integer blends (align false).
    for (h, w, oh, ow, align) in [
        (4usize, 5usize, 7usize, 3usize, false),
        (4, 5, 7, 3, true),
        (3, 4, 12, 8, false),
    ] {
        let x0: Vec<f32> = (0..2 * h * w)
            .map(|i| ((i * 13) % 7) as f32 / 7.0)
            .collect();
        let weights = Tensor::<4>::random([1, 2, oh, ow], Distribution::Default, &ad);
        let weights_host = values(weights.clone());
        let objective = |x: Vec<f32>| -> f64 {
            let x = Tensor::<4>::from_data(TensorData::new(x, [1, 2, h, w]), &device);
            let wt = Tensor::<4>::from_data(
                TensorData::new(weights_host.clone(), [1, 2, oh, ow]),
                &device,
            );
            let s: f32 = (resize_bilinear(x, [oh, ow], align).unwrap() * wt)
                .sum()
                .into_scalar();
            s as f64
        };

        let x =
            Tensor::<4>::from_data(TensorData::new(x0.clone(), [1, 2, h, w]), &ad).require_grad();
        let loss = (resize_bilinear(x.clone(), [oh, ow], align).unwrap() * weights).sum();
        let grads = loss.backward();
        let analytic = values(
            x.grad(&grads)
                .expect("resize must carry a gradient to its input"),
        );

        let eps = 1e-2f32;
        for i in 0..x0.len() {
            let mut plus = x0.clone();
            plus[i] += eps;
            let mut minus = x0.clone();
            minus[i] -= eps;
            let numeric = (objective(plus) - objective(minus)) / (2.0 * eps as f64);
            assert!(
                (numeric - analytic[i] as f64).abs() < 2e-3,
                "align {align}, element {i}: finite difference {numeric} vs gradient {}",
                analytic[i]
            );
        }
        // The gradient is not trivially zero: every input pixel with weight feeds some output.
        assert!(analytic.iter().any(|g| g.abs() > 1e-3));
    }
}

#[test]
fn gradient_matches_finite_differences_on_flex() {
    check_gradient(Device::flex());
}

#[test]
fn gradient_matches_finite_differences_on_ndarray() {
    check_gradient(Device::ndarray());
}

#[test]
fn zero_sizes_are_an_error() {
    let device = Device::flex();
    let x = Tensor::<4>::zeros([1, 1, 4, 4], &device);
    let err = resize_bilinear(x, [0, 3], false).unwrap_err();
    assert_eq!(
        err,
        ResizeError::ZeroSize {
            input: [4, 4],
            output: [0, 3]
        }
    );
    assert!(err.to_string().contains("4x4 -> output 0x3"));
}

#[test]
fn matrix_rows_are_pytorch_weights() {
    // 3 -> 2, half-pixel: src = (d + 0.5) · 1.5 − 0.5 = 0.25, 1.75.
    let m = interpolation_matrix(3, 2, false);
    assert_close(&m, &[0.75, 0.25, 0.0, 0.0, 0.25, 0.75], 1e-6, "3->2");
}
