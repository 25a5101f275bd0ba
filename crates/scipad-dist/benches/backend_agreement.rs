//! Same weights and inputs on two backends: do the training step's losses, outputs,
//! gradients and the Adam update agree?
//!
//! ```text
//! cargo bench -p scipad-dist --bench backend_agreement [--features cuda] -- \
//!     [--backend cuda] [--reference ndarray] [--pose scipad|baseline] [--size full|tiny] \
//!     [--height 96] [--width 320] [--batch 2] [--set key=value]... [--eval-only] [--no-eval]
//!     [--json FILE]
//! ```
//! SCIPaD's multi-frame framework: `--set model.depth="manydepth" --set
//! loss.preset="scipad_release" --set loss.matching_augmentation=false` (the augmentations
//! draw from each backend's own random stream).
//! The reference trainer builds the weights (seeded); the other loads them byte for byte.
//! Auto-masking's tie-breaking noise is turned off (each backend has its own random stream).
//! Reports, per quantity, the relative error `‖a − b‖₂ / ‖a‖₂` and the largest element-wise
//! `|a − b| / (|a| + 1e-6 · max|a|)`. It lives here rather than in scipad-train because the
//! gradient flattening it compares with is the all-reduce's (`scipad_dist::flat`).

use burn::module::Module;
use burn::tensor::Tensor;
use scipad_dist::flat::{flatten, parameter_values, sync_running_statistics};
use scipad_model::manydepth::{LookupFrame, ManyDepthInput};
use scipad_train::backend::open_device;
use scipad_train::batch::synthetic_batch;
use scipad_train::config::BackendKind;
use scipad_train::model::{copy_weights, PoseNet};
use scipad_train::step::TrainStep;
use scipad_train::trainer::Trainer;
use scipad_train::TrainConfig;

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_string())
}

/// Every `--set key=value`: further configuration overrides (e.g. `loss.automask=false`).
fn sets() -> Vec<String> {
    let args: Vec<String> = std::env::args().collect();
    args.windows(2)
        .filter(|w| w[0] == "--set")
        .map(|w| w[1].clone())
        .collect()
}

/// `(relative L2 error, largest element-wise relative error, ‖a‖₂)` of `b` against `a`.
fn compare(a: &[f32], b: &[f32]) -> (f64, f64, f64) {
    assert_eq!(a.len(), b.len(), "the two backends gave different sizes");
    let scale = a.iter().fold(0f64, |m, &x| m.max(x.abs() as f64));
    let (mut num, mut den, mut worst) = (0f64, 0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        let d = (x as f64 - y as f64).abs();
        num += d * d;
        den += (x as f64) * (x as f64);
        worst = worst.max(d / ((x as f64).abs() + 1e-6 * scale));
    }
    ((num / den.max(f64::MIN_POSITIVE)).sqrt(), worst, den.sqrt())
}

/// The gradient section of `module`'s flattened gradients.
fn grad_only<M: Module>(module: &M, grads: &burn::optim::GradientsParams) -> Vec<f32> {
    let mut f = flatten(module, grads, false);
    f.values.truncate(f.gradient_len);
    f.values
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("float data")
}

/// `--cost-volume-stages`: ManyDepth's cost volume stage by stage on `device`, from fixed
/// host inputs, so two backends' stages can be compared (where does a disagreement start?).
/// `warped_permuted_grid` probes burn-cubecl 0.22's grid_sample, which ignores the grid's
/// last stride (session 22): it disagrees on cuda/wgpu/cpu until burn fixes that, while
/// `warped` (`Project3D`'s grid, a fresh tensor since) must agree.
fn cost_volume_stages(device: &burn::tensor::Device) -> Vec<(&'static str, Vec<f32>)> {
    use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
    use burn::tensor::TensorData;
    use scipad_geometry::camera::{BackprojectDepth, Project3D};
    let (d, c, h, w) = (8usize, 4usize, 12usize, 16usize);
    // A fixed pseudo-random stream (the same on every backend).
    let mut state = 12345u64;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32) / (1u64 << 24) as f32
    };
    let mut host = |n: usize| (0..n).map(|_| next()).collect::<Vec<f32>>();
    let current = Tensor::<4>::from_data(TensorData::new(host(c * h * w), [1, c, h, w]), device);
    let lookup = Tensor::<4>::from_data(TensorData::new(host(c * h * w), [1, c, h, w]), device);
    let (fx, fy, cx, cy) = (
        0.58 * w as f32,
        1.92 * h as f32,
        0.5 * w as f32,
        0.5 * h as f32,
    );
    #[rustfmt::skip]
    let (k, inv_k, pose) = (
        [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        [1.0 / fx, 0.0, -cx / fx, 0.0, 0.0, 1.0 / fy, -cy / fy, 0.0,
         0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        // 2 cm sideways, 30 cm along the optical axis.
        [1.0, 0.0, 0.0, 0.02, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0f32],
    );
    let mat = |m: [f32; 16], n: usize| {
        Tensor::<3>::from_data(TensorData::new(m.to_vec(), [1, 4, 4]), device).repeat_dim(0, n)
    };
    let bins: Vec<f32> = (0..d).map(|i| 1.0 + i as f32).collect();
    let bins_t = Tensor::<1>::from_data(TensorData::new(bins.clone(), [d]), device);
    let depths = bins_t.reshape([d, 1, 1, 1]).expand([d, 1, h, w]);
    let points = BackprojectDepth::new(h, w)
        .forward(depths, mat(inv_k, d))
        .expect("backproject");
    let pix = Project3D::new(h, w)
        .forward(points.clone(), mat(k, d), mat(pose, d))
        .expect("project");
    let sample = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Zeros)
        .with_align_corners(true);
    let features = lookup.clone().expand([d, c, h, w]);
    let warp = |grid: Tensor<4>| values(features.clone().grid_sample_2d(grid, sample.clone()));
    let warped = warp(pix.clone());
    let via_host = warp(Tensor::<4>::from_data(pix.clone().into_data(), device));
    // The same grid as a permuted view of [D, 2, h, w] (what `Project3D` returned before).
    let planes = Tensor::<4>::from_data(pix.clone().permute([0, 3, 1, 2]).into_data(), device);
    let permuted = warp(planes.permute([0, 2, 3, 1]));
    let diffs = (features.grid_sample_2d(pix.clone(), sample.clone())
        - current.clone().expand([d, c, h, w]))
    .abs()
    .mean_dim(1);
    let volume = scipad_model::manydepth::build_cost_volume(
        current,
        &[scipad_model::manydepth::Lookup {
            features: lookup,
            pose: mat(pose, 1),
        }],
        mat(k, 1),
        mat(inv_k, 1),
        &bins,
    )
    .expect("cost volume");
    vec![
        ("points", values(points)),
        ("pix", values(pix)),
        ("warped", warped),
        ("warped_grid_via_host", via_host),
        ("warped_permuted_grid", permuted),
        ("diffs", values(diffs)),
        ("volume", values(volume.volume)),
        ("confidence", values(volume.confidence)),
        ("matching_depth", values(volume.matching_depth)),
    ]
}

fn main() {
    let backend = arg("--backend", "cuda");
    if std::env::args().any(|a| a == "--cost-volume-stages") {
        let reference = arg("--reference", "ndarray");
        let open = |name: &str| {
            open_device(BackendKind::parse(name).unwrap_or_else(|e| panic!("{e}")))
                .unwrap_or_else(|e| panic!("{e}"))
        };
        let (a, c) = (open(&reference), open(&backend));
        for ((name, x), (_, y)) in cost_volume_stages(&a)
            .into_iter()
            .zip(cost_volume_stages(&c))
        {
            let (l2, worst, norm) = compare(&x, &y);
            eprintln!("{name:<28} rel L2 {l2:.3e}   max elem rel {worst:.3e}   norm {norm:.3e}");
        }
        return;
    }
    let reference = arg("--reference", "ndarray");
    let pose = arg("--pose", "scipad");
    let size = arg("--size", "full");
    let (h, w, b): (usize, usize, usize) = (
        arg("--height", "96").parse().expect("--height"),
        arg("--width", "320").parse().expect("--width"),
        arg("--batch", "2").parse().expect("--batch"),
    );
    let config = TrainConfig::load(
        None,
        &[
            format!("model.pose_net={pose:?}"),
            format!("model.size={size:?}"),
            format!("data.height={h}"),
            format!("data.width={w}"),
            format!("optim.batch_size={b}"),
            "loss.automask_noise=0.0".to_string(),
        ]
        .into_iter()
        .chain(sets())
        .collect::<Vec<_>>(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let open = |name: &str| {
        let kind = BackendKind::parse(name).unwrap_or_else(|e| panic!("{e}"));
        let device = open_device(kind).unwrap_or_else(|e| panic!("{e}"));
        Trainer::new(config.clone(), &device)
            .unwrap_or_else(|e| panic!("{e}"))
            .0
    };
    let mut a = open(&reference);
    let mut c = open(&backend);
    c.map_model(|m| {
        copy_weights(a.model(), m).unwrap_or_else(|e| panic!("the reference weights: {e}"))
    });
    let weights = compare(&parameter_values(a.model()), &parameter_values(c.model()));
    assert_eq!(weights.0, 0.0, "the weights did not transfer exactly");

    let batch = synthetic_batch(b, h, w);
    let mut report = Vec::new();
    let mut row = |name: &str, (l2, worst, norm): (f64, f64, f64)| {
        eprintln!("{name:<28} rel L2 {l2:.3e}   max elem rel {worst:.3e}   norm {norm:.3e}");
        report.push(format!(
            "\"{name}\":{{\"rel_l2\":{l2:.4e},\"max_elem_rel\":{worst:.4e},\"norm\":{norm:.4e}}}"
        ));
    };

    // Forward outputs: DepthNet's scale-0 disparity on the target frame.
    let disp = |t: &Trainer| {
        let frame = batch.to_device(t.device()).frames_aug[0].clone();
        values(t.model().depth.forward(frame).expect("DepthNet").disp[0].clone())
    };
    row("disparity_scale0", compare(&disp(&a), &disp(&c)));

    // Inference, as evaluation and the probes run it: the validation copy of the model (no
    // autodiff, BatchNorm on its running statistics), on the un-augmented target, for the
    // whole batch and for its first sample alone; encoder stages, every decoder scale and
    // the depth map, so a disagreement can be placed.
    let eval = |t: &Trainer, n: usize| {
        let valid = t.model().valid();
        let frame = batch.to_device(t.device()).frames[0]
            .clone()
            .narrow(0, 0, n);
        let stages: Vec<Vec<f32>> = valid
            .depth
            .encoder
            .forward(frame.clone())
            .expect("encoder")
            .into_iter()
            .map(values)
            .collect();
        let disp = valid.depth.forward(frame).expect("DepthNet").disp;
        let depth = values(valid.depth.depth(disp[0].clone()).depth);
        (
            stages,
            disp.into_iter().map(values).collect::<Vec<_>>(),
            depth,
        )
    };
    let mut lows = Vec::new();
    // `--no-eval`: no inference rows (on a GPU their kernels take minutes to compile, which
    // the training step's rows then lack: session 22).
    let eval_sizes = match (std::env::args().any(|a| a == "--no-eval"), b > 1) {
        (true, _) => vec![],
        (false, true) => vec![b, 1],
        (false, false) => vec![1],
    };
    for n in eval_sizes {
        let ((sa, da, za), (sc, dc, zc)) = (eval(&a, n), eval(&c, n));
        for (i, (x, y)) in sa.iter().zip(&sc).enumerate() {
            row(&format!("eval_b{n}.encoder_stage{i}"), compare(x, y));
        }
        for (i, (x, y)) in da.iter().zip(&dc).enumerate() {
            row(&format!("eval_b{n}.disparity_scale{i}"), compare(x, y));
        }
        row(&format!("eval_b{n}.depth"), compare(&za, &zc));
        // A depth map must be positive everywhere: 1 / (disp · (1/min − 1/max) + 1/max).
        let lowest = zc.iter().fold(f32::INFINITY, |m, &v| m.min(v));
        eprintln!("eval_b{n}.depth on {backend}: lowest value {lowest:.4e}");
        lows.push(format!("\"eval_b{n}.depth_min\":{lowest:.4e}"));
    }

    // The multi-frame framework's parts in training mode (autodiff, no backward yet), so a
    // disagreement in its step can be placed: the student on a fixed forward motion (cost
    // volume, confidence, matching depth, disparities), and the framework objective's terms
    // and masks on the model's own poses.
    if a.model().multi.is_some() {
        let student = |t: &Trainer| {
            let d = batch.to_device(t.device());
            let multi = t.model().multi.as_ref().expect("checked above");
            // Identity rotation, 0.3 m along the optical axis: most pixels stay in view.
            let mut pose = Vec::new();
            for _ in 0..b {
                pose.extend_from_slice(&[
                    1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0,
                    1.0,
                ]);
            }
            let pose =
                Tensor::<3>::from_data(burn::tensor::TensorData::new(pose, [b, 4, 4]), t.device());
            let previous = d.offsets.iter().position(|&o| o == -1).expect("frame -1");
            let target = d.offsets.iter().position(|&o| o == 0).expect("frame 0");
            let range = multi.depth_bin_tracker();
            let out = multi
                .forward(ManyDepthInput {
                    image: d.frames_aug[target].clone(),
                    lookups: vec![LookupFrame {
                        image: d.frames_aug[previous].clone(),
                        pose,
                    }],
                    k: d.k.clone(),
                    inv_k: d.inv_k.clone(),
                    min_depth_bin: range.min_depth,
                    max_depth_bin: range.max_depth,
                })
                .expect("ManyDepth student");
            let mut parts = vec![
                ("student.cost_volume", values(out.cost.volume)),
                ("student.confidence", values(out.cost.confidence)),
                ("student.matching_depth", values(out.cost.matching_depth)),
            ];
            for (s, disp) in out.disp.into_iter().enumerate() {
                let name: &'static str = [
                    "student.disp0",
                    "student.disp1",
                    "student.disp2",
                    "student.disp3",
                ][s];
                parts.push((name, values(disp)));
            }
            parts
        };
        for ((name, x), (_, y)) in student(&a).into_iter().zip(student(&c)) {
            let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
            eprintln!(
                "{name}: mean {:.4e} on the reference, {:.4e} on {backend}",
                mean(&x),
                mean(&y)
            );
            row(name, compare(&x, &y));
        }
        let step = TrainStep::from_config(&config);
        let objective = |t: &Trainer| {
            let d = batch.to_device(t.device());
            let out = step
                .forward_framework(t.model(), &d, None)
                .expect("framework objective");
            [
                ("framework.teacher_depth", values(out.teacher_depth)),
                (
                    "framework.student_photometric",
                    values(out.student_photometric),
                ),
                (
                    "framework.teacher_photometric",
                    values(out.teacher_photometric),
                ),
                ("framework.consistency", values(out.consistency)),
                (
                    "framework.multi_frame_fraction",
                    values(out.multi_frame_fraction),
                ),
            ]
        };
        for ((name, x), (_, y)) in objective(&a).into_iter().zip(objective(&c)) {
            if x.len() == 1 {
                eprintln!("{name}: {} on the reference, {} on {backend}", x[0], y[0]);
            }
            row(name, compare(&x, &y));
        }
    }

    // `--eval-only`: stop after the inference rows (no training step, so no backward kernels
    // to compile and tune on a GPU).
    let losses = if std::env::args().any(|a| a == "--eval-only") {
        String::new()
    } else {
        let (ga, ma) = a.gradients(&batch).expect("reference step");
        let (gc, mc) = c.gradients(&batch).expect("step");
        for (name, x, y) in [
            ("loss", ma.loss, mc.loss),
            ("photometric", ma.photometric, mc.photometric),
            ("smoothness", ma.smoothness, mc.smoothness),
            (
                "automask_fraction",
                ma.automask_fraction,
                mc.automask_fraction,
            ),
            // The multi-frame framework's terms (0 on both for the Monodepth2 objective).
            ("consistency", ma.consistency, mc.consistency),
            ("triplet", ma.triplet, mc.triplet),
            (
                "multi_frame_fraction",
                ma.multi_frame_fraction,
                mc.multi_frame_fraction,
            ),
        ] {
            row(name, compare(&[x], &[y]));
        }
        sync_running_statistics(a.model());
        sync_running_statistics(c.model());
        let fa = flatten(a.model(), &ga, true);
        let fc = flatten(c.model(), &gc, true);
        row(
            "gradients",
            compare(&fa.values[..fa.gradient_len], &fc.values[..fc.gradient_len]),
        );
        // Where the gradient disagreement sits, network by network.
        let part =
            |name: &str, fa: Vec<f32>, fc: Vec<f32>, row: &mut dyn FnMut(&str, (f64, f64, f64))| {
                row(&format!("gradients.{name}"), compare(&fa, &fc));
            };
        {
            let (ma_, mc_) = (a.model(), c.model());
            part(
                "depth.encoder",
                grad_only(&ma_.depth.encoder, &ga),
                grad_only(&mc_.depth.encoder, &gc),
                &mut row,
            );
            part(
                "depth.decoder",
                grad_only(&ma_.depth.decoder, &ga),
                grad_only(&mc_.depth.decoder, &gc),
                &mut row,
            );
            if let (Some(x), Some(y)) = (&ma_.multi, &mc_.multi) {
                part("multi", grad_only(x, &ga), grad_only(y, &gc), &mut row);
            }
            match (&ma_.pose, &mc_.pose) {
                (PoseNet::Scipad(x), PoseNet::Scipad(y)) => {
                    if let (Some(p), Some(q)) = (&x.semantic, &y.semantic) {
                        part(
                            "pose.semantic",
                            grad_only(p, &ga),
                            grad_only(q, &gc),
                            &mut row,
                        );
                    }
                    if let (Some(p), Some(q)) = (&x.pca, &y.pca) {
                        part("pose.pca", grad_only(p, &ga), grad_only(q, &gc), &mut row);
                    }
                    if let (Some(p), Some(q)) = (&x.hpei, &y.hpei) {
                        part("pose.hpei", grad_only(p, &ga), grad_only(q, &gc), &mut row);
                    }
                    part(
                        "pose.decoder",
                        grad_only(&x.decoder, &ga),
                        grad_only(&y.decoder, &gc),
                        &mut row,
                    );
                }
                (x, y) => part("pose", grad_only(x, &ga), grad_only(y, &gc), &mut row),
            }
        }
        row(
            "batchnorm_running_stats",
            compare(&fa.values[fa.gradient_len..], &fc.values[fc.gradient_len..]),
        );
        a.apply(ga, 1e-4).unwrap_or_else(|e| panic!("{e}"));
        c.apply(gc, 1e-4).unwrap_or_else(|e| panic!("{e}"));
        row(
            "weights_after_adam",
            compare(&parameter_values(a.model()), &parameter_values(c.model())),
        );
        // How far one Adam step moves the weights: the scale the disagreement above is read against.
        let moved = compare(
            &parameter_values(&open(&reference).model().clone()),
            &parameter_values(a.model()),
        );
        row("adam_step_size_reference", moved);
        format!("\"loss\":[{},{}],", ma.loss, mc.loss)
    };

    let summary = format!(
        "{{\"backend\":\"{backend}\",\"reference\":\"{reference}\",\"pose\":\"{pose}\",\"size\":\"{size}\",\
         \"height\":{h},\"width\":{w},\"batch\":{b},{losses}{}}}",
        report.into_iter().chain(lows).collect::<Vec<_>>().join(",")
    );
    println!("{summary}");
    let json = arg("--json", "");
    if !json.is_empty() {
        std::fs::write(&json, format!("{summary}\n")).unwrap_or_else(|e| panic!("{json}: {e}"));
    }
}
