//! ResNet encoder: stage shapes, early stopping, input checks, normalisation, ReLU switch.

use burn::tensor::{Device, Distribution, Tensor};
use scipad_model::resnet::{
    InputSizeError, ModelSize, ResnetDepth, ResnetEncoderConfig, INPUT_MEAN, INPUT_STD,
};

fn image(device: &Device, dims: [usize; 4]) -> Tensor<4> {
    device.seed(7);
    Tensor::random(dims, Distribution::Uniform(0.0, 1.0), device)
}

#[test]
fn tiny_resnet18_stage_shapes() {
    let device = Device::flex();
    let config = ResnetEncoderConfig::preset(ResnetDepth::Resnet18, ModelSize::Tiny, 3);
    assert_eq!(config.stage_channels(), vec![16, 16, 32, 64, 128]);
    let encoder = config.init(&device);
    assert_eq!(encoder.stage_channels(), config.stage_channels());
    let features = encoder.forward(image(&device, [2, 3, 64, 128])).unwrap();
    let dims: Vec<[usize; 4]> = features.iter().map(|f| f.dims()).collect();
    assert_eq!(
        dims,
        vec![
            [2, 16, 32, 64],
            [2, 16, 16, 32],
            [2, 32, 8, 16],
            [2, 64, 4, 8],
            [2, 128, 2, 4]
        ]
    );
}

#[test]
fn tiny_resnet50_stage_shapes_and_six_channel_input() {
    let device = Device::flex();
    let config = ResnetEncoderConfig::preset(ResnetDepth::Resnet50, ModelSize::Tiny, 6);
    assert_eq!(config.stage_channels(), vec![16, 64, 128, 256, 512]);
    let encoder = config.init(&device);
    assert_eq!(encoder.conv1.weight.dims(), [16, 6, 7, 7]);
    let features = encoder.forward(image(&device, [1, 6, 64, 64])).unwrap();
    let dims: Vec<[usize; 4]> = features.iter().map(|f| f.dims()).collect();
    assert_eq!(
        dims,
        vec![
            [1, 16, 32, 32],
            [1, 64, 16, 16],
            [1, 128, 8, 8],
            [1, 256, 4, 4],
            [1, 512, 2, 2]
        ]
    );
}

#[test]
fn stopping_after_layer3_skips_layer4() {
    let device = Device::flex();
    let config =
        ResnetEncoderConfig::preset(ResnetDepth::Resnet50, ModelSize::Tiny, 3).with_num_layers(3);
    let encoder = config.init(&device);
    assert!(encoder.layer4.is_none());
    assert!(encoder.layer3.is_some());
    assert_eq!(encoder.num_layers(), 3);
    // Total stride 16: 32x32 is accepted (deepest map 2x2), which a full encoder rejects.
    assert_eq!(encoder.total_stride(), 16);
    let features = encoder.forward(image(&device, [1, 3, 32, 48])).unwrap();
    assert_eq!(features.len(), 4);
    assert_eq!(features[3].dims(), [1, 256, 2, 3]);
}

#[test]
fn sizes_not_multiple_of_32_are_rejected() {
    let device = Device::flex();
    let encoder =
        ResnetEncoderConfig::preset(ResnetDepth::Resnet18, ModelSize::Tiny, 3).init(&device);
    let err = encoder
        .forward(Tensor::zeros([1, 3, 190, 640], &device))
        .unwrap_err();
    assert_eq!(
        err,
        InputSizeError::NotMultiple {
            network: "ResnetEncoder",
            height: 190,
            width: 640,
            multiple: 32
        }
    );
    assert!(err.to_string().contains("multiples of 32"), "{err}");

    let err = encoder
        .forward(Tensor::zeros([1, 3, 32, 64], &device))
        .unwrap_err();
    assert!(
        matches!(err, InputSizeError::TooSmall { minimum: 64, .. }),
        "{err}"
    );

    let err = encoder
        .forward(Tensor::zeros([1, 6, 64, 64], &device))
        .unwrap_err();
    assert_eq!(
        err,
        InputSizeError::Channels {
            network: "ResnetEncoder",
            expected: 3,
            got: 6
        }
    );
}

#[test]
fn input_is_normalised_inside_the_encoder() {
    let device = Device::flex();
    let encoder =
        ResnetEncoderConfig::preset(ResnetDepth::Resnet18, ModelSize::Tiny, 3).init(&device);
    let mut raw = encoder.clone();
    raw.normalize_input = false;
    let x = image(&device, [1, 3, 64, 64]);
    let normalised = x.clone().sub_scalar(INPUT_MEAN).div_scalar(INPUT_STD);
    let a = encoder.forward(x).unwrap();
    let b = raw.forward(normalised.clone()).unwrap();
    let c = raw.forward(normalised.mul_scalar(2.0)).unwrap();
    a[4].to_data()
        .assert_approx_eq::<f32>(&b[4].to_data(), Default::default());
    // ...and the comparison can fail: another input gives another output.
    let diff: f32 = (a[4].clone() - c[4].clone()).abs().max().into_scalar();
    assert!(diff > 1e-3);
}

#[test]
fn last_block_relu_switch() {
    let device = Device::flex();
    let config = ResnetEncoderConfig::preset(ResnetDepth::Resnet18, ModelSize::Tiny, 3);
    let with_relu = config.init(&device);
    let mut without = with_relu.clone();
    without.last_block_relu = false;
    let x = image(&device, [1, 3, 64, 64]);
    let a = with_relu.forward(x.clone()).unwrap();
    let b = without.forward(x).unwrap();
    for k in 1..5 {
        let min_a: f32 = a[k].clone().min().into_scalar();
        let min_b: f32 = b[k].clone().min().into_scalar();
        assert!(min_a >= 0.0, "stage {k} after ReLU has {min_a}");
        assert!(
            min_b < 0.0,
            "stage {k} without the final ReLU should have negative values"
        );
    }
    // The stem is unaffected.
    a[0].to_data()
        .assert_approx_eq::<f32>(&b[0].to_data(), Default::default());
}
