//! The full-size SCIPaD PoseNet: parameter counts against the released architecture and the
//! shapes of a 192x640 pass (the 320x1024 pass is `#[ignore]`d: it is slow on a CI CPU).

mod pose_scipad_common;

use burn::tensor::{Device, Tensor};
use pose_scipad_common::{tensor4, Rng};
use scipad_geometry::camera::inverse_intrinsics_matrix;
use scipad_model::params::count_parameters;
use scipad_model::pose_scipad::{ScipadPoseInput, ScipadPoseNetConfig, SourceFrame};

/// Trainable parameters of the released PoseNet, counted by hand from its PyTorch modules
/// (leaving out its unused 4th HPEI reduction, 49,664, and 4th gate):
/// ResNet-18 without fc, 6-ch conv1: 11,176,512 + 64*3*49 = 11,185,920;
/// PCA: f 288 + 192 + 9,312, g 384 + 192 + 9,312 = 19,680;
/// HPEI: reductions 6,208 + 12,416 + 24,832, 3x3 convs 73,856 + 295,168 + 1,180,160, gates 3
/// = 1,592,643; decoder 131,328 + 16,448 + 390 = 148,166.
const RELEASED_TRAINABLE: usize = 11_185_920 + 19_680 + 1_592_643 + 148_166;
/// torchvision ResNet-50 conv1 + bn1 + layer1..layer3 (25,557,032 - fc 2,049,000 - layer4
/// 14,964,736).
const RESNET50_TO_LAYER3: usize = 8_543_296;

#[test]
fn parameter_counts_match_the_released_architecture() {
    let net = ScipadPoseNetConfig::new().init(&Device::flex()).unwrap();
    let count = count_parameters(&net);
    println!(
        "SCIPaD PoseNet: {} trainable, {} frozen",
        count.trainable, count.frozen
    );
    assert_eq!(count.trainable, RELEASED_TRAINABLE);
    assert_eq!(count.frozen, RESNET50_TO_LAYER3);
}

fn full_size_pass(h: usize, w: usize) {
    let device = Device::flex();
    let net = ScipadPoseNetConfig::new().init(&device).unwrap();
    let mut rng = Rng::new(1);
    let mut image = |c: usize| {
        tensor4(
            (0..c * h * w).map(|_| rng.uniform()).collect(),
            [1, c, h, w],
            &device,
        )
    };
    let frame0 = image(3);
    let source = image(3);
    let depth0 = image(1).mul_scalar(20.0).add_scalar(1.0);
    let inv_k = inverse_intrinsics_matrix(
        0.58 * w as f32,
        1.92 * h as f32,
        0.5 * w as f32,
        0.5 * h as f32,
        &device,
    );
    let d = net
        .forward_detailed(ScipadPoseInput {
            frame0,
            source,
            source_frame: SourceFrame::Next,
            depth0,
            inv_k,
        })
        .unwrap();
    let semantic = d.semantic.unwrap();
    for (i, c) in [64, 128, 256, 512].into_iter().enumerate() {
        assert_eq!(semantic[i].dims(), [1, c, h >> (i + 2), w >> (i + 2)]);
    }
    let flows = d.flows.unwrap();
    let positional = d.positional.unwrap();
    for i in 0..3 {
        assert_eq!(flows[i].flow.dims(), [1, 2, h >> (i + 2), w >> (i + 2)]);
        assert_eq!(positional[i].dims(), [1, 96, h >> (i + 2), w >> (i + 2)]);
    }
    assert_eq!(d.fused.dims(), [1, 512, h / 32, w / 32]);
    let aa: Tensor<3> = d.output.pose.axisangle;
    assert_eq!(aa.dims(), [1, 1, 3]);
}

#[test]
fn full_size_shapes_at_192x640() {
    full_size_pass(192, 640);
}

#[test]
#[ignore = "full-size 320x1024 pass takes tens of seconds on a 2-core CPU"]
fn full_size_shapes_at_320x1024() {
    full_size_pass(320, 1024);
}
