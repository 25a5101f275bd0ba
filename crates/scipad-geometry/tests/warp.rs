//! End-to-end checks of the warping conventions: identity pose gives the image back, a known
//! translation at a known depth shifts it by the expected number of pixels.
#![allow(deprecated)] // Device::ndarray is deprecated in favour of flex, but users asked for it.

use burn::prelude::*;
use burn::tensor::Distribution;
use scipad_geometry::camera::{intrinsics_matrix, inverse_intrinsics_matrix};
use scipad_geometry::pose::translation_matrix;
use scipad_geometry::warp::{reproject, MONODEPTH2_ALIGN_CORNERS};

const H: usize = 8;
const W: usize = 12;
const F: f32 = 10.0;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// Warps `image` with a constant depth and a pure translation, corner-aligned.
fn warp_translated(image: Tensor<4>, depth: f32, t: [f32; 3], align_corners: bool) -> Tensor<4> {
    let device = image.device();
    let [b, _, h, w] = image.dims();
    let k = intrinsics_matrix(
        F,
        F,
        (w as f32 - 1.0) / 2.0,
        (h as f32 - 1.0) / 2.0,
        &device,
    )
    .repeat_dim(0, b);
    let inv_k = inverse_intrinsics_matrix(
        F,
        F,
        (w as f32 - 1.0) / 2.0,
        (h as f32 - 1.0) / 2.0,
        &device,
    )
    .repeat_dim(0, b);
    let t = translation_matrix(Tensor::<2>::from_data([t], &device).repeat_dim(0, b));
    let depth = Tensor::<4>::full([b, 1, h, w], depth, &device);
    reproject(image, depth, inv_k, k, t, align_corners).unwrap()
}

fn check_identity(device: Device) {
    let image = Tensor::<4>::random([2, 3, H, W], Distribution::Default, &device);
    let warped = warp_translated(image.clone(), 5.0, [0.0; 3], MONODEPTH2_ALIGN_CORNERS);
    let (a, b) = (values(warped), values(image));
    let max = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(max < 1e-5, "identity warp changed the image by {max}");
}

#[test]
fn identity_pose_gives_the_image_back_on_flex() {
    check_identity(Device::flex());
}

#[test]
fn identity_pose_gives_the_image_back_on_ndarray() {
    check_identity(Device::ndarray());
}

/// Documents why we pass `align_corners = true`: Monodepth2's `W − 1` normalisation sampled
/// with PyTorch ≥ 1.3's default (`false`) moves even the identity warp.
#[test]
fn half_pixel_sampling_of_corner_normalised_coordinates_moves_the_image() {
    let device = Device::flex();
    let image = Tensor::<4>::random([1, 1, H, W], Distribution::Default, &device);
    let warped = warp_translated(image.clone(), 5.0, [0.0; 3], false);
    let (a, b) = (values(warped), values(image));
    let max = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(max > 0.01, "expected a visible shift, got at most {max}");
}

/// With depth 5 and a translation of 1 along x, a point moves by F · 1 / 5 = 2 pixels in the
/// source camera, so the synthesised target reads the source 2 columns to the right; columns
/// that fall outside repeat the border (border padding).
#[test]
fn translation_shifts_by_focal_times_baseline_over_depth() {
    let device = Device::flex();
    let image = Tensor::<4>::random([1, 2, H, W], Distribution::Default, &device);
    let src = values(image.clone());
    let at = |c: usize, y: usize, x: usize| src[(c * H + y) * W + x];

    let warped = values(warp_translated(image.clone(), 5.0, [1.0, 0.0, 0.0], true));
    for c in 0..2 {
        for y in 0..H {
            for x in 0..W {
                let expected = at(c, y, (x + 2).min(W - 1));
                let got = warped[(c * H + y) * W + x];
                assert!(
                    (got - expected).abs() < 1e-5,
                    "x shift at ({c},{y},{x}): {got} vs {expected}"
                );
            }
        }
    }

    // Depth 10, translation −1 along y: one row up.
    let warped = values(warp_translated(image.clone(), 10.0, [0.0, -1.0, 0.0], true));
    for c in 0..2 {
        for y in 0..H {
            for x in 0..W {
                let expected = at(c, y.saturating_sub(1), x);
                let got = warped[(c * H + y) * W + x];
                assert!(
                    (got - expected).abs() < 1e-5,
                    "y shift at ({c},{y},{x}): {got} vs {expected}"
                );
            }
        }
    }

    // Half a pixel: the mean of the two neighbours.
    let warped = values(warp_translated(image, 10.0, [0.5, 0.0, 0.0], true));
    for y in 0..H {
        for x in 0..W - 1 {
            let expected = 0.5 * (at(0, y, x) + at(0, y, x + 1));
            let got = warped[y * W + x];
            assert!(
                (got - expected).abs() < 1e-5,
                "half shift at ({y},{x}): {got} vs {expected}"
            );
        }
    }
}

/// The warp is differentiable in the source image, the depth and the pose.
#[test]
fn gradients_reach_image_depth_and_translation() {
    let ad = Device::flex().autodiff();
    let image = Tensor::<4>::random([1, 1, H, W], Distribution::Default, &ad).require_grad();
    let target = Tensor::<4>::random([1, 1, H, W], Distribution::Default, &ad);
    let depth = Tensor::<4>::full([1, 1, H, W], 5.0, &ad).require_grad();
    let translation = Tensor::<2>::from_data([[0.3f32, 0.1, 0.0]], &ad).require_grad();
    let (cx, cy) = ((W as f32 - 1.0) / 2.0, (H as f32 - 1.0) / 2.0);
    let warped = reproject(
        image.clone(),
        depth.clone(),
        inverse_intrinsics_matrix(F, F, cx, cy, &ad),
        intrinsics_matrix(F, F, cx, cy, &ad),
        translation_matrix(translation.clone()),
        true,
    )
    .unwrap();
    let grads = (warped - target).abs().mean().backward();
    for (name, g) in [
        ("image", image.grad(&grads).map(values)),
        ("depth", depth.grad(&grads).map(values)),
        ("translation", translation.grad(&grads).map(values)),
    ] {
        let g = g.unwrap_or_else(|| panic!("no gradient reached the {name}"));
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}: non-finite gradient"
        );
        assert!(g.iter().any(|v| v.abs() > 1e-6), "{name}: zero gradient");
    }
}
