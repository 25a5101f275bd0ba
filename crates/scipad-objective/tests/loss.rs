//! The whole objective: gradients to disparities and pose, forward + backward on flex and
//! ndarray, and an end-to-end check on a synthetic shifted image.
#![allow(deprecated)] // Device::ndarray is deprecated in favour of flex, but users asked for it.

use burn::prelude::*;
use burn::tensor::Distribution;
use scipad_geometry::camera::{intrinsics_matrix, inverse_intrinsics_matrix};
use scipad_geometry::pose::transformation_from_parameters;
use scipad_objective::loss::{disp_to_depth, LossInputs, MonodepthLossConfig};
use scipad_objective::ObjectiveError;

const H: usize = 16;
const W: usize = 32;
const F: f32 = 10.0;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_scalar()
}

fn intrinsics(b: usize, device: &Device) -> (Tensor<3>, Tensor<3>) {
    let (cx, cy) = ((W as f32 - 1.0) / 2.0, (H as f32 - 1.0) / 2.0);
    (
        intrinsics_matrix(F, F, cx, cy, device).repeat_dim(0, b),
        inverse_intrinsics_matrix(F, F, cx, cy, device).repeat_dim(0, b),
    )
}

/// A smooth texture; its x-variation stops 5 columns before the right edge, so a warp that
/// reads past the edge (border padding) still finds the right colour.
fn texture(x: f32, y: f32) -> [f32; 3] {
    let xc = x.min(W as f32 - 5.0);
    [
        0.5 + 0.25 * (0.9 * xc + 0.3 * y).sin() + 0.2 * (0.5 * y - 0.7 * xc).cos(),
        0.5 + 0.3 * (0.6 * xc - 0.8 * y).sin(),
        0.5 + 0.2 * (1.3 * xc).cos() * (0.4 * y).sin(),
    ]
}

/// `[1, 3, H, W]` image of `texture(x − shift, y)`.
fn render(shift: f32, device: &Device) -> Tensor<4> {
    let mut data = vec![0.0f32; 3 * H * W];
    for y in 0..H {
        for x in 0..W {
            let c = texture(x as f32 - shift, y as f32);
            for ch in 0..3 {
                data[(ch * H + y) * W + x] = c[ch];
            }
        }
    }
    Tensor::from_data(TensorData::new(data, [1, 3, H, W]), device)
}

/// Sigmoid-space disparities at 4 scales whose depth is `depth` everywhere.
fn constant_disparities(
    depth: f64,
    config: &MonodepthLossConfig,
    device: &Device,
) -> Vec<Tensor<4>> {
    let (min_disp, max_disp) = (1.0 / config.max_depth, 1.0 / config.min_depth);
    let disp = ((1.0 / depth - min_disp) / (max_disp - min_disp)) as f32;
    (0..4)
        .map(|s| Tensor::<4>::full([1, 1, H >> s, W >> s], disp, device))
        .collect()
}

#[test]
fn disp_to_depth_spans_min_to_max_depth() {
    let device = Device::flex();
    let d = values(disp_to_depth(
        Tensor::<1>::from_data([0.0f32, 1.0, 0.5], &device),
        0.1,
        100.0,
    ));
    assert!((d[0] - 100.0).abs() < 1e-3 && (d[1] - 0.1).abs() < 1e-6);
    let expected = 1.0 / (0.01 + 0.5 * (10.0 - 0.01));
    assert!((d[2] as f64 - expected).abs() < 1e-6);
}

/// With the correct depth (5 m) and pose (1 m along x, so a 2-pixel shift) the source warps
/// onto the target and the photometric loss is near zero; a wrong pose makes it larger.
#[test]
fn correct_depth_and_pose_give_near_zero_photometric_loss() {
    let device = Device::flex();
    let config = MonodepthLossConfig::new();
    let target = render(0.0, &device);
    let source = render(2.0, &device); // the scene seen from 1 m to the right (F · 1 / 5 = 2 px)
    let (k, inv_k) = intrinsics(1, &device);
    let photometric = |tx: f32, automask: bool| {
        let t = transformation_from_parameters(
            Tensor::<2>::zeros([1, 3], &device),
            Tensor::<2>::from_data([[tx, 0.0, 0.0]], &device),
            false,
        );
        let out = config
            .clone()
            .with_automask(automask)
            .compute(LossInputs {
                target: target.clone(),
                target_pyramid: None,
                sources: vec![source.clone()],
                disparities: constant_disparities(5.0, &config, &device),
                k: k.clone(),
                inv_k: inv_k.clone(),
                transforms: vec![t],
            })
            .unwrap();
        (scalar(out.photometric), scalar(out.automask_fraction))
    };
    let (right, masked) = photometric(1.0, true);
    assert!(right < 2e-3, "photometric loss with the true pose: {right}");
    assert!(
        masked < 0.15,
        "{masked} of the pixels masked although the warp is right"
    );
    for wrong in [0.0f32, 0.5, 1.5, -1.0] {
        for automask in [false, true] {
            let (loss, _) = photometric(wrong, automask);
            assert!(
                loss > 10.0 * right.max(1e-3),
                "tx = {wrong} (automask {automask}): {loss} is not clearly above {right}"
            );
        }
    }

    // A static scene (source = target) with a moving pose: auto-masking ignores most pixels.
    let t = transformation_from_parameters(
        Tensor::<2>::zeros([1, 3], &device),
        Tensor::<2>::from_data([[1.0f32, 0.0, 0.0]], &device),
        false,
    );
    let out = config
        .compute(LossInputs {
            target: target.clone(),
            target_pyramid: None,
            sources: vec![target.clone()],
            disparities: constant_disparities(5.0, &config, &device),
            k,
            inv_k,
            transforms: vec![t],
        })
        .unwrap();
    let masked = scalar(out.automask_fraction);
    assert!(masked > 0.75, "only {masked} of a static scene masked");
    assert!(scalar(out.photometric) < 1e-3);
}

/// Forward and backward through the whole objective: every disparity scale and both pose
/// parameter sets receive finite, non-zero gradients, and total = photometric + smoothness.
fn forward_backward(device: Device) {
    let ad = device.autodiff();
    let config = MonodepthLossConfig::new();
    let b = 2;
    let target = Tensor::<4>::random([b, 3, H, W], Distribution::Default, &ad);
    let sources: Vec<Tensor<4>> = (0..2)
        .map(|_| Tensor::<4>::random([b, 3, H, W], Distribution::Default, &ad))
        .collect();
    let disparities: Vec<Tensor<4>> = (0..4)
        .map(|s| {
            Tensor::<4>::random(
                [b, 1, H >> s, W >> s],
                Distribution::Uniform(0.05, 0.5),
                &ad,
            )
            .require_grad()
        })
        .collect();
    let axisangles: Vec<Tensor<2>> = (0..2)
        .map(|_| {
            Tensor::<2>::random([b, 3], Distribution::Uniform(-0.05, 0.05), &ad).require_grad()
        })
        .collect();
    let translations: Vec<Tensor<2>> = (0..2)
        .map(|_| Tensor::<2>::random([b, 3], Distribution::Uniform(-0.3, 0.3), &ad).require_grad())
        .collect();
    let transforms = vec![
        transformation_from_parameters(axisangles[0].clone(), translations[0].clone(), true),
        transformation_from_parameters(axisangles[1].clone(), translations[1].clone(), false),
    ];
    let (k, inv_k) = intrinsics(b, &ad);
    let out = config
        .compute(LossInputs {
            target,
            target_pyramid: None,
            sources,
            disparities: disparities.clone(),
            k,
            inv_k,
            transforms,
        })
        .unwrap();
    assert_eq!(out.per_scale.len(), 4);
    let (total, photo, smooth) = (
        scalar(out.total.clone()),
        scalar(out.photometric.clone()),
        scalar(out.smoothness.clone()),
    );
    assert!((total - (photo + smooth)).abs() < 1e-5 * total.max(1.0));
    let fraction = scalar(out.automask_fraction.clone());
    assert!((0.0..=1.0).contains(&fraction));

    let grads = out.total.backward();
    let check = |name: String, g: Option<Tensor<2>>| {
        let g = values(g.unwrap_or_else(|| panic!("no gradient reached {name}")));
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}: non-finite gradient"
        );
        assert!(g.iter().any(|v| v.abs() > 0.0), "{name}: zero gradient");
    };
    for (s, d) in disparities.iter().enumerate() {
        check(
            format!("disparity scale {s}"),
            d.grad(&grads).map(|g| g.reshape([b, (H >> s) * (W >> s)])),
        );
    }
    for i in 0..2 {
        check(format!("axis-angle {i}"), axisangles[i].grad(&grads));
        check(format!("translation {i}"), translations[i].grad(&grads));
    }
}

#[test]
fn forward_backward_on_flex() {
    forward_backward(Device::flex());
}

#[test]
fn forward_backward_on_ndarray() {
    forward_backward(Device::ndarray());
}

#[test]
fn a_given_target_pyramid_is_used_for_smoothness() {
    let device = Device::flex();
    let config = MonodepthLossConfig::new().with_automask(false);
    let target = render(0.0, &device);
    let (k, inv_k) = intrinsics(1, &device);
    let disparities: Vec<Tensor<4>> = (0..4)
        .map(|s| Tensor::<4>::random([1, 1, H >> s, W >> s], Distribution::Default, &device))
        .collect();
    let inputs = |pyramid: Option<Vec<Tensor<4>>>| LossInputs {
        target: target.clone(),
        target_pyramid: pyramid,
        sources: vec![render(1.0, &device)],
        disparities: disparities.clone(),
        k: k.clone(),
        inv_k: inv_k.clone(),
        transforms: vec![Tensor::<2>::eye(4, &device).unsqueeze_dim(0)],
    };
    // A flat pyramid has no edges, so smoothness is not down-weighted anywhere: larger.
    let flat: Vec<Tensor<4>> = (0..4)
        .map(|s| Tensor::<4>::full([1, 3, H >> s, W >> s], 0.5, &device))
        .collect();
    let with_edges = scalar(config.compute(inputs(None)).unwrap().smoothness);
    let flat = scalar(config.compute(inputs(Some(flat))).unwrap().smoothness);
    assert!(flat > with_edges, "{flat} vs {with_edges}");
}

#[test]
fn bad_inputs_name_the_field() {
    let device = Device::flex();
    let config = MonodepthLossConfig::new();
    let target = render(0.0, &device);
    let (k, inv_k) = intrinsics(1, &device);
    let good = LossInputs {
        target: target.clone(),
        target_pyramid: None,
        sources: vec![target.clone()],
        disparities: constant_disparities(5.0, &config, &device),
        k,
        inv_k,
        transforms: vec![Tensor::<2>::eye(4, &device).unsqueeze_dim(0)],
    };
    assert!(config.compute(good.clone()).is_ok());

    let mut three_scales = good.clone();
    three_scales.disparities.pop();
    let err = config.compute(three_scales).unwrap_err();
    assert!(
        err.to_string().starts_with("LossInputs.disparities:"),
        "{err}"
    );

    let mut no_transform = good.clone();
    no_transform.transforms.clear();
    let err = config.compute(no_transform).unwrap_err();
    assert!(err.to_string().contains("LossInputs.transforms"), "{err}");

    let mut bad_source = good.clone();
    bad_source.sources = vec![Tensor::zeros([1, 3, H, W + 1], &device)];
    let err = config.compute(bad_source).unwrap_err();
    assert!(
        matches!(err, ObjectiveError::Shape { ref field, .. } if field == "LossInputs.sources[0]"),
        "{err}"
    );

    let err = config
        .clone()
        .with_max_depth(0.05)
        .compute(good.clone())
        .unwrap_err();
    assert!(
        err.to_string().contains("MonodepthLossConfig.max_depth"),
        "{err}"
    );
    let err = config.with_num_scales(0).compute(good).unwrap_err();
    assert!(
        err.to_string().contains("MonodepthLossConfig.num_scales"),
        "{err}"
    );
}

#[test]
fn defaults_are_monodepth2s() {
    let c = MonodepthLossConfig::new();
    assert_eq!((c.ssim_weight, c.l1_weight), (0.85, 0.15));
    assert_eq!(c.smoothness_weight, 1e-3);
    assert_eq!(c.num_scales, 4);
    assert!(c.automask && !c.avg_reprojection);
    assert_eq!(c.automask_noise, 1e-5);
    assert_eq!((c.min_depth, c.max_depth), (0.1, 100.0));
    assert!(!c.upsample_align_corners && c.warp_align_corners);
}
