//! Baseline (Monodepth2) PoseNet: shapes at full size, pair concatenation, the decoder's
//! arithmetic, input checks and gradients on flex and ndarray.

use burn::tensor::activation::relu;
use burn::tensor::{Device, Distribution, Tensor, Tolerance};
use scipad_model::params::gradient_coverage;
use scipad_model::pose_baseline::BaselinePoseNetConfig;
use scipad_model::resnet::{InputSizeError, ModelSize};

fn image(device: &Device, dims: [usize; 4]) -> Tensor<4> {
    Tensor::random(dims, Distribution::Uniform(0.0, 1.0), device)
}

/// Full-size network, batch 1: one forward per resolution on flex.
#[test]
fn full_size_shapes_at_every_level() {
    let device = Device::flex();
    let net = BaselinePoseNetConfig::new().init(&device);
    assert_eq!(net.encoder.conv1.weight.dims(), [64, 6, 7, 7]);
    for (h, w) in [(192, 640), (320, 1024)] {
        let features = net.encoder.forward(image(&device, [1, 6, h, w])).unwrap();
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
        let pose = net.decoder.forward(&[features[4].clone()]);
        assert_eq!(pose.axisangle.dims(), [1, 1, 3]);
        assert_eq!(pose.translation.dims(), [1, 1, 3]);
    }
}

#[test]
fn forward_pair_concatenates_in_the_given_order() {
    let device = Device::flex();
    let net = BaselinePoseNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let a = image(&device, [2, 3, 64, 96]);
    let b = image(&device, [2, 3, 64, 96]);
    let direct = net
        .forward(Tensor::cat(vec![a.clone(), b.clone()], 1))
        .unwrap();
    let pair = net.forward_pair(a.clone(), b.clone()).unwrap();
    let swapped = net.forward_pair(b, a).unwrap();
    pair.axisangle
        .to_data()
        .assert_approx_eq::<f32>(&direct.axisangle.to_data(), Tolerance::absolute(1e-7));
    pair.translation
        .to_data()
        .assert_approx_eq::<f32>(&direct.translation.to_data(), Tolerance::absolute(1e-7));
    let diff: f32 = (pair.translation - swapped.translation)
        .abs()
        .max()
        .into_scalar();
    assert!(diff > 0.0, "swapping the frames must change the prediction");
}

/// The decoder is squeeze → ReLU → pose_0 → ReLU → pose_1 → ReLU → pose_2 → mean → × 0.01,
/// axis-angle first; recompute it step by step from its layers.
#[test]
fn decoder_output_is_the_scaled_mean_of_pose_2() {
    let device = Device::flex();
    let net = BaselinePoseNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let features = net
        .encoder
        .forward(image(&device, [2, 6, 64, 128]))
        .unwrap();
    let deepest = features[4].clone();
    let pose = net.decoder.forward(std::slice::from_ref(&deepest));
    let d = &net.decoder;
    let x = relu(d.squeeze.forward(deepest));
    let x = relu(d.pose_0.forward(x));
    let x = relu(d.pose_1.forward(x));
    let x = d.pose_2.forward(x); // [2, 6, 2, 4]
    let mean = x
        .mean_dim(3)
        .mean_dim(2)
        .reshape([2, 1, 6])
        .mul_scalar(0.01);
    let expected_rot = mean.clone().slice([0..2, 0..1, 0..3]);
    let expected_trans = mean.slice([0..2, 0..1, 3..6]);
    pose.axisangle
        .to_data()
        .assert_approx_eq::<f32>(&expected_rot.to_data(), Tolerance::absolute(1e-7));
    pose.translation
        .to_data()
        .assert_approx_eq::<f32>(&expected_trans.to_data(), Tolerance::absolute(1e-7));
}

#[test]
fn forward_rejects_bad_sizes_with_an_error() {
    let device = Device::flex();
    let net = BaselinePoseNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let err = net
        .forward(Tensor::zeros([1, 6, 192, 630], &device))
        .unwrap_err();
    assert!(
        matches!(err, InputSizeError::NotMultiple { multiple: 32, .. }),
        "{err}"
    );
    let err = net
        .forward(Tensor::zeros([1, 3, 192, 640], &device))
        .unwrap_err();
    assert!(
        matches!(
            err,
            InputSizeError::Channels {
                expected: 6,
                got: 3,
                ..
            }
        ),
        "{err}"
    );
}

fn gradients_reach_every_parameter(device: Device) {
    let device = device.autodiff();
    device.seed(5);
    let net = BaselinePoseNetConfig::new()
        .with_size(ModelSize::Tiny)
        .init(&device);
    let pose = net
        .forward_pair(
            image(&device, [2, 3, 64, 96]),
            image(&device, [2, 3, 64, 96]),
        )
        .unwrap();
    let w = Tensor::<3>::random([2, 1, 3], Distribution::Normal(0.0, 1.0), &device);
    let loss = (pose.axisangle * w.clone()).sum() + (pose.translation * w).sum();
    let grads = loss.backward();
    let coverage = gradient_coverage(&net, &grads);
    assert!(
        coverage.trainable > 60,
        "only {} parameters checked",
        coverage.trainable
    );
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
