//! DepthNet: shapes at every level (full size, 192x640 and 320x1024), input checks,
//! disparity → depth, nearest upsampling, and gradients on flex and ndarray.

use burn::tensor::{Device, Distribution, Tensor, TensorData, Tolerance};
use scipad_model::depth_decoder::{elu, upsample_nearest_x2};
use scipad_model::depth_net::{disp_to_depth, DepthNetConfig};
use scipad_model::params::gradient_coverage;
use scipad_model::resnet::{InputSizeError, ModelSize};

fn image(device: &Device, dims: [usize; 4]) -> Tensor<4> {
    Tensor::random(dims, Distribution::Uniform(0.0, 1.0), device)
}

/// Full-size network, batch 1: one forward per resolution on flex (a few seconds).
#[test]
fn full_size_shapes_at_every_level() {
    let device = Device::flex();
    let net = DepthNetConfig::new().init(&device);
    for (h, w) in [(192, 640), (320, 1024)] {
        let features = net.encoder.forward(image(&device, [1, 3, h, w])).unwrap();
        let dims: Vec<[usize; 4]> = features.iter().map(|f| f.dims()).collect();
        assert_eq!(
            dims,
            vec![
                [1, 64, h / 2, w / 2],
                [1, 64, h / 4, w / 4],
                [1, 128, h / 8, w / 8],
                [1, 256, h / 16, w / 16],
                [1, 512, h / 32, w / 32],
            ]
        );
        let disp = net.decoder.forward(&features);
        for (s, d) in disp.iter().enumerate() {
            assert_eq!(d.dims(), [1, 1, h >> s, w >> s], "scale {s} at {h}x{w}");
            let min: f32 = d.clone().min().into_scalar();
            let max: f32 = d.clone().max().into_scalar();
            assert!(
                min > 0.0 && max < 1.0,
                "sigmoid range at scale {s}: {min}..{max}"
            );
        }
    }
}

#[test]
fn forward_rejects_bad_sizes_with_an_error() {
    let device = Device::flex();
    let net = DepthNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let err = net
        .forward(Tensor::zeros([1, 3, 100, 640], &device))
        .unwrap_err();
    assert!(
        matches!(
            err,
            InputSizeError::NotMultiple {
                height: 100,
                width: 640,
                ..
            }
        ),
        "{err}"
    );
    let err = net
        .forward(Tensor::zeros([1, 3, 192, 650], &device))
        .unwrap_err();
    assert!(err.to_string().contains("192x650"), "{err}");
    assert!(net.forward(Tensor::zeros([1, 3, 64, 96], &device)).is_ok());
}

#[test]
fn disp_to_depth_maps_onto_the_depth_range() {
    let device = Device::flex();
    let disp = Tensor::<4>::from_data(
        TensorData::new(vec![0.0f32, 1.0, 0.5], [1, 1, 1, 3]),
        &device,
    );
    let out = disp_to_depth(disp.clone(), 0.1, 100.0);
    // 1/100 + (10 - 1/100) * 0.5 = 5.005
    let expected = TensorData::new(vec![100.0f32, 0.1, 1.0 / 5.005], [1, 1, 1, 3]);
    out.depth
        .to_data()
        .assert_approx_eq::<f32>(&expected, Tolerance::rel_abs(1e-5, 1e-6));
    let expected = TensorData::new(vec![0.01f32, 10.0, 5.005], [1, 1, 1, 3]);
    out.scaled_disp
        .to_data()
        .assert_approx_eq::<f32>(&expected, Tolerance::rel_abs(1e-5, 1e-6));
    // SCIPaD's release uses 80 m.
    let out = DepthNetConfig::new()
        .with_max_depth(80.0)
        .with_size(ModelSize::Tiny)
        .init(&device)
        .depth(disp);
    let max: f32 = out.depth.max().into_scalar();
    assert!((max - 80.0).abs() < 1e-3, "{max}");
}

#[test]
fn nearest_upsampling_copies_each_pixel_into_a_2x2_block() {
    let device = Device::flex();
    let x = Tensor::<4>::from_data(
        TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0], [1, 1, 2, 3]),
        &device,
    );
    let y = upsample_nearest_x2(x);
    let expected = TensorData::new(
        vec![
            1.0f32, 1.0, 2.0, 2.0, 3.0, 3.0, //
            1.0, 1.0, 2.0, 2.0, 3.0, 3.0, //
            4.0, 4.0, 5.0, 5.0, 6.0, 6.0, //
            4.0, 4.0, 5.0, 5.0, 6.0, 6.0,
        ],
        [1, 1, 4, 6],
    );
    y.to_data().assert_eq(&expected, true);
}

/// Forward and backward through the tiny network; every trainable parameter gets a gradient.
fn gradients_reach_every_parameter(device: Device) {
    let device = device.autodiff();
    device.seed(3);
    let net = DepthNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let out = net.forward(image(&device, [2, 3, 64, 96])).unwrap();
    // Random weights so batch norm's mean subtraction cannot cancel the gradient.
    let loss = out
        .disp
        .iter()
        .map(|d| (d.clone() * image(&device, d.dims())).mean())
        .reduce(|a, b| a + b)
        .unwrap();
    let grads = loss.backward();
    let coverage = gradient_coverage(&net, &grads);
    assert!(
        coverage.trainable > 80,
        "only {} parameters checked",
        coverage.trainable
    );
    assert_eq!(coverage.frozen, 0);
    assert!(coverage.is_complete(), "{coverage:#?}");
}

#[test]
fn gradients_reach_every_parameter_on_flex() {
    gradients_reach_every_parameter(Device::flex());
}

/// ndarray is deprecated upstream in favour of flex, but users asked for it: keep it working.
#[test]
#[allow(deprecated)]
fn gradients_reach_every_parameter_on_ndarray() {
    gradients_reach_every_parameter(Device::ndarray());
}

#[test]
fn frozen_encoder_gets_no_gradient() {
    use burn::module::Module;
    let device = Device::flex().autodiff();
    let mut net = DepthNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    net.encoder = net.encoder.no_grad();
    let out = net.forward(image(&device, [2, 3, 64, 64])).unwrap();
    let grads = out.disp[0].clone().mean().backward();
    let coverage = gradient_coverage(&net, &grads);
    assert!(coverage.frozen > 0);
    assert!(coverage.frozen_with_grad.is_empty(), "{coverage:#?}");
    assert!(coverage
        .trainable_without_grad
        .iter()
        .all(|p| !p.starts_with("encoder")));
}

/// The decoder's ELU: PyTorch's values, and a finite gradient for large activations, where
/// burn's `activation::elu` gives NaN (its `exp` overflows in the branch it discards).
#[test]
fn elu_matches_pytorch_and_its_gradient_stays_finite() {
    let device = Device::flex().autodiff();
    let values = [-30.0f32, -2.0, -0.5, 0.0, 0.5, 3.0, 88.0, 89.0, 200.0, 1e30];
    let x = Tensor::<1>::from_data(TensorData::new(values.to_vec(), [values.len()]), &device)
        .require_grad();
    let y = elu(x.clone());
    let expected: Vec<f32> = values
        .iter()
        .map(|&v| if v > 0.0 { v } else { v.exp_m1() })
        .collect();
    y.clone().into_data().assert_approx_eq::<f32>(
        &TensorData::new(expected, [values.len()]),
        Tolerance::rel_abs(1e-6, 1e-6),
    );
    let grads = y.sum().backward();
    let g: Vec<f32> = x.grad(&grads).unwrap().into_data().iter::<f32>().collect();
    let expected: Vec<f32> = values
        .iter()
        .map(|&v| if v > 0.0 { 1.0 } else { v.exp() })
        .collect();
    for ((v, got), want) in values.iter().zip(&g).zip(&expected) {
        assert!(
            (got - want).abs() <= 1e-6,
            "d elu / dx at {v}: {got}, expected {want}"
        );
    }

    // The trap this avoids: burn's own ELU, same input.
    let x =
        Tensor::<1>::from_data(TensorData::new(vec![1.0f32, 100.0], [2]), &device).require_grad();
    let grads = burn::tensor::activation::elu(x.clone(), 1.0)
        .sum()
        .backward();
    let g: Vec<f32> = x.grad(&grads).unwrap().into_data().iter::<f32>().collect();
    assert!(
        g[0] == 1.0 && g[1].is_nan(),
        "burn's activation::elu no longer gives NaN at 100 ({g:?}): its own may be used again"
    );
}
