#![cfg(feature = "cpu")]
//! cubecl's CPU runtime with fusion (`--features cpu`) runs the same fusion compiler and
//! kernel IR as the CUDA and wgpu backends, so a fusion bug in inference shows up here
//! without a GPU. Not in CI (burn with `cpu` is a second ~30 min build on 2 cores):
//! `cargo test --profile dev -p scipad-train --features cpu --test fused_cpu_backend`.

use burn::module::Module;
use burn::tensor::Device;
use scipad_train::backend::open_device;
use scipad_train::config::BackendKind;
use scipad_train::cross_check::compare;
use scipad_train::model::{build_model, copy_weights, DepthBranch, ScipadModel};
use scipad_train::TrainConfig;

const SIZE: (usize, usize) = (96, 320);

fn model(device: &Device, preset: &str) -> ScipadModel {
    let config = TrainConfig::load(
        None,
        &[
            "model.size=\"tiny\"".into(),
            format!("loss.preset={preset:?}"),
            format!("data.height={}", SIZE.0),
            format!("data.width={}", SIZE.1),
        ],
    )
    .unwrap();
    device.seed(config.run.seed);
    build_model(&config.model, device).unwrap().0
}

/// The flex reference and the same weights on `cpu.autodiff()` seen through `valid()`, as
/// the trainer's evaluation sees them.
fn pair(preset: &str) -> (ScipadModel, ScipadModel, Device, Device) {
    let flex = Device::flex();
    let cpu = open_device(BackendKind::Cpu).unwrap();
    let reference = model(&flex.clone().autodiff(), preset).valid();
    let fused = copy_weights(&reference, model(&cpu.clone().autodiff(), preset))
        .unwrap()
        .valid();
    (reference, fused, flex, cpu)
}

/// The evaluation's own inference path (scaled disparity and pose of the test pair), for
/// the single-frame DepthNet and for ManyDepth's student and its teacher. Before the sync in
/// `ScipadModel::predict_depth`, the disparity was off by a relative 747 (single) and 622
/// (manydepth's student), with negative depths. After it: below 1e-7 and 2e-4 (the student's
/// cost volume takes an argmin over 96 depth bins, which amplifies rounding).
#[test]
fn evaluation_inference_agrees_with_flex() {
    for preset in ["monodepth2", "manydepth"] {
        let (reference, fused, flex, cpu) = pair(preset);
        for branch in [DepthBranch::Student, DepthBranch::Teacher] {
            let found = compare(
                (&reference, &flex),
                (&fused, &cpu),
                branch,
                (SIZE.1 as u32, SIZE.0 as u32),
            )
            .unwrap();
            eprintln!("{preset} {branch:?}: {found:?}");
            let limit = if preset == "manydepth" { 1e-3 } else { 1e-4 };
            assert!(found.worst() < limit, "{preset} {branch:?}: {found:?}");
        }
    }
}
