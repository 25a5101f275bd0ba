//! Parameter counts against the reference architectures.
//!
//! Expected numbers are worked out by hand from the layer shapes (see the comments), and
//! agree with torchvision's published totals minus the `fc` head:
//! ResNet-18 11,689,512 − 513,000 = 11,176,512; ResNet-50 25,557,032 − 2,049,000 = 23,508,032.

use burn::module::Module;
use burn::tensor::Device;
use scipad_model::depth_net::DepthNetConfig;
use scipad_model::params::{count_parameters, parameter_report, ParamCount};
use scipad_model::pose_baseline::BaselinePoseNetConfig;
use scipad_model::resnet::{ModelSize, ResnetDepth, ResnetEncoderConfig};

const RESNET18_NO_FC: usize = 11_176_512;
const RESNET50_NO_FC: usize = 23_508_032;
/// ResNet-50 layer4: block 0 (1x1 1024→512, 3x3 512→512, 1x1 512→2048, downsample 1024→2048,
/// four batch norms) = 524,288 + 2,359,296 + 1,048,576 + 2,097,152 + 2·(512+512+2048+2048)
/// = 6,039,552; blocks 1, 2 (1x1 2048→512, 3x3, 1x1 512→2048, three batch norms)
/// = 1,048,576 + 2,359,296 + 1,048,576 + 2·(512+512+2048) = 4,462,592 each.
const RESNET50_LAYER4: usize = 6_039_552 + 2 * 4_462_592;
/// Monodepth2 decoder: upconv 4: 2·(512·256·9 + 256); 3: 2·(256·128·9 + 128);
/// 2: 2·(128·64·9 + 64); 1: (64·32·9 + 32) + (96·32·9 + 32); 0: (32·16·9 + 16) + (16·16·9 + 16);
/// dispconvs: (16 + 32 + 64 + 128)·9 + 4.
const DEPTH_DECODER: usize = 2_359_808 + 590_080 + 147_584 + 46_144 + 6_944 + 2_164;
/// conv1 with 6 inputs adds 64·3·49 weights.
const RESNET18_6CH: usize = RESNET18_NO_FC + 64 * 3 * 49;
/// squeeze 512·256 + 256, pose_0 and pose_1 256·256·9 + 256, pose_2 256·6 + 6.
const POSE_DECODER: usize = 131_328 + 2 * 590_080 + 1_542;

#[test]
fn resnet_encoders_match_torchvision() {
    let device = Device::flex();
    let r18 = ResnetEncoderConfig::new().init(&device);
    assert_eq!(
        count_parameters(&r18),
        ParamCount {
            trainable: RESNET18_NO_FC,
            frozen: 0
        }
    );
    let r50 = ResnetEncoderConfig::new()
        .with_depth(ResnetDepth::Resnet50)
        .init(&device);
    assert_eq!(count_parameters(&r50).trainable, RESNET50_NO_FC);
    // The frozen branch without layer4: about 8.5 M.
    let r50_3 = ResnetEncoderConfig::new()
        .with_depth(ResnetDepth::Resnet50)
        .with_num_layers(3)
        .init(&device)
        .no_grad();
    let count = count_parameters(&r50_3);
    assert_eq!(
        count,
        ParamCount {
            trainable: 0,
            frozen: RESNET50_NO_FC - RESNET50_LAYER4
        }
    );
    assert_eq!(count.frozen, 8_543_296);
}

#[test]
fn networks_match_the_reference_sizes() {
    let device = Device::flex();
    let depth = count_parameters(&DepthNetConfig::new().init(&device));
    assert_eq!(depth.trainable, RESNET18_NO_FC + DEPTH_DECODER); // 14,329,236 ≈ 14.3 M
    let pose = count_parameters(&BaselinePoseNetConfig::new().init(&device));
    assert_eq!(pose.trainable, RESNET18_6CH + POSE_DECODER); // 12,498,950 ≈ 12.5 M
}

#[test]
fn frozen_parameters_are_counted_separately_on_any_device() {
    for device in [Device::flex(), Device::flex().autodiff()] {
        let mut net = DepthNetConfig::new()
            .with_size(ModelSize::Tiny)
            .init(&device);
        let all = count_parameters(&net);
        let encoder = count_parameters(&net.encoder);
        net.encoder = net.encoder.no_grad();
        let count = count_parameters(&net);
        assert_eq!(count.frozen, encoder.trainable);
        assert_eq!(count.trainable, all.trainable - encoder.trainable);
        assert_eq!(count.total(), all.total());
    }
}

#[test]
fn report_lists_networks_with_reference_numbers() {
    let report = parameter_report(ModelSize::Full);
    println!("{report}");
    let depth = report
        .lines()
        .find(|l| l.starts_with("DepthNet"))
        .expect("DepthNet row");
    assert!(
        depth.contains("14.33 M") && depth.contains("~14.3 M"),
        "{depth}"
    );
    let pose = report
        .lines()
        .find(|l| l.starts_with("Baseline PoseNet"))
        .expect("PoseNet row");
    assert!(
        pose.contains("12.50 M") && pose.contains("~12.5 M"),
        "{pose}"
    );
    let scipad = report
        .lines()
        .find(|l| l.starts_with("SCIPaD PoseNet"))
        .expect("SCIPaD row");
    assert!(scipad.contains("~13.0 M + 8.5 M frozen"), "{scipad}");
    let tiny = parameter_report(ModelSize::Tiny);
    assert!(
        tiny.contains("`tiny`") && !tiny.contains("14.33 M"),
        "{tiny}"
    );
}
