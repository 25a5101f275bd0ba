#![cfg(feature = "cpu")]
//! cubecl's CPU runtime with fusion (`--features cpu`) runs the same fusion compiler and
//! kernel IR as the CUDA and wgpu backends, so a fusion bug in inference shows up here
//! without a GPU. Not in CI (burn with `cpu` is a second ~30 min build on 2 cores):
//! `cargo test --profile dev -p scipad-train --features cpu --test fused_cpu_backend`.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use scipad_model::depth_decoder::elu;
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

/// Each float gradient of `module`'s parameters in `grads`, flattened in module order.
fn gradients<M: Module>(module: &M, grads: &burn::tensor::Gradients) -> Vec<f32> {
    struct Collect<'a>(&'a burn::tensor::Gradients, Vec<f32>);
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if let Some(g) = param.grad(self.0) {
                self.1.extend(g.into_data().iter::<f32>());
            }
        }
    }
    let mut v = Collect(grads, Vec::new());
    module.visit(&mut v);
    v.1
}

/// Largest absolute difference relative to the reference's largest magnitude.
fn relative_error(reference: &[f32], found: &[f32]) -> f32 {
    assert_eq!(reference.len(), found.len());
    let scale = reference
        .iter()
        .fold(0f32, |m, v| m.max(v.abs()))
        .max(1e-12);
    let worst = reference
        .iter()
        .zip(found)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    if found.iter().any(|v| !v.is_finite()) {
        return f32::INFINITY;
    }
    worst / scale
}

/// The decoder's ELU (`scipad_model::depth_decoder::elu`) under fusion: values and
/// gradients against flex, on both sides of the float32 overflow of `exp` (x ≈ 88.7) where
/// burn's own `activation::elu` has a NaN gradient, with pending elementwise work on both
/// sides of it as in the decoder.
#[test]
fn decoder_elu_and_its_gradient_agree_with_flex_under_fusion() {
    let n = 4096;
    let values: Vec<f32> = (0..n)
        .map(|i| -120.0 + 240.0 * i as f32 / n as f32)
        .collect();
    let weights: Vec<f32> = (0..n)
        .map(|i| ((i * 7919) % 13) as f32 / 13.0 - 0.5)
        .collect();
    type Elu = fn(Tensor<1>) -> Tensor<1>;
    // Session 18's first fix (a CUDA run with it did not learn), for comparison...
    let first_fix: Elu =
        |x| burn::tensor::activation::relu(x.clone()) + x.clamp_max(0.0).exp().sub_scalar(1.0);
    // ...and burn's own, whose gradient is NaN above ~88.7 (so compared below 80 only).
    let burns: Elu = |x| burn::tensor::activation::elu(x, 1.0);
    let run = |device: &Device, f: Elu, values: &[f32]| {
        let n = values.len();
        let x =
            Tensor::<1>::from_data(TensorData::new(values.to_vec(), [n]), device).require_grad();
        let w = Tensor::<1>::from_data(TensorData::new(weights[..n].to_vec(), [n]), device);
        let y = f(x.clone().mul_scalar(2.0).sub_scalar(1.0)).mul_scalar(0.5);
        let grads = (y.clone() * w).sum().backward();
        let g = x.grad(&grads).unwrap();
        (
            y.into_data().iter::<f32>().collect::<Vec<_>>(),
            g.into_data().iter::<f32>().collect::<Vec<_>>(),
        )
    };
    let (flex, cpu) = (
        Device::flex().autodiff(),
        open_device(BackendKind::Cpu).unwrap().autodiff(),
    );
    let below_80: Vec<f32> = values
        .iter()
        .copied()
        .filter(|v| 2.0 * v - 1.0 < 80.0)
        .collect();
    let mut ours = (0.0, 0.0);
    for (name, f, values) in [
        ("scipad's elu", elu::<1> as Elu, &values[..]),
        ("relu(x) + exp(min(x, 0)) - 1", first_fix, &values[..]),
        ("burn's elu (x < 80)", burns, &below_80[..]),
    ] {
        let (y_ref, g_ref) = run(&flex, f, values);
        let (y, g) = run(&cpu, f, values);
        let (ey, eg) = (relative_error(&y_ref, &y), relative_error(&g_ref, &g));
        eprintln!("{name} under fusion: values {ey:e}, gradients {eg:e}");
        if name == "scipad's elu" {
            ours = (ey, eg);
        }
    }
    assert!(
        ours.0 < 1e-6 && ours.1 < 1e-6,
        "values {:e}, gradients {:e}",
        ours.0,
        ours.1
    );
}

/// The DepthNet in training mode, forward and backward, under fusion: every scale's
/// disparity and the decoder's and encoder's gradients against flex. Slow: it had not
/// finished after 15 minutes on the 2-vCPU VM (session 18; the CPU JIT compiles every
/// kernel of the backward pass through LLVM), so run it on a machine with more cores.
#[test]
fn depth_net_training_gradients_agree_with_flex() {
    let flex = Device::flex().autodiff();
    let cpu = open_device(BackendKind::Cpu).unwrap().autodiff();
    let reference = model(&flex, "monodepth2");
    let fused = copy_weights(&reference, model(&cpu, "monodepth2")).unwrap();
    let (h, w) = SIZE;
    let pixels: Vec<f32> = (0..2 * 3 * h * w)
        .map(|i| ((i * 2654435761usize) % 1000) as f32 / 1000.0)
        .collect();
    let run = |m: &ScipadModel, device: &Device| {
        let image = Tensor::<4>::from_data(TensorData::new(pixels.clone(), [2, 3, h, w]), device);
        let out = m.depth.forward(image).unwrap();
        let mut disp = Vec::new();
        let mut loss = None;
        for (s, d) in out.disp.into_iter().enumerate() {
            disp.extend(d.clone().into_data().iter::<f32>());
            let term = d.powi_scalar(2).mean().mul_scalar(1.0 + s as f64);
            loss = Some(match loss {
                None => term,
                Some(l) => l + term,
            });
        }
        let grads = loss.unwrap().backward();
        (
            disp,
            gradients(&m.depth.decoder, &grads),
            gradients(&m.depth.encoder, &grads),
        )
    };
    let (d_ref, dec_ref, enc_ref) = run(&reference, &flex);
    let (d, dec, enc) = run(&fused, &cpu);
    let errors = [
        relative_error(&d_ref, &d),
        relative_error(&dec_ref, &dec),
        relative_error(&enc_ref, &enc),
    ];
    eprintln!(
        "depth net under fusion: disparities, decoder gradients, encoder gradients {errors:?}"
    );
    assert!(errors.iter().all(|e| *e < 1e-3), "{errors:?}");
}
