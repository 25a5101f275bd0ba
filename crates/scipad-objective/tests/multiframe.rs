//! ManyDepth's multi-frame masks and consistency loss, the released auto-mask, and TriDepth's
//! triplet loss, on small cases computed by hand (and the triplet loss also against a
//! direct window-by-window evaluation).

use burn::prelude::*;
use scipad_objective::multiframe::{
    automask, consistency_loss, masked_mean, matching_mask, multi_frame_masks, upsample_nearest,
    MultiFrameMaskOptions,
};
use scipad_objective::triplet::TripletLossConfig;

fn t4(v: Vec<f32>, shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn close(a: f32, b: f64, tol: f64) -> bool {
    (a as f64 - b).abs() <= tol
}

#[test]
fn nearest_upsampling_repeats_blocks() {
    let device = Device::flex();
    let x = t4(vec![1.0, 2.0, 3.0, 4.0], [1, 1, 2, 2], &device);
    let y = values(upsample_nearest(x, 2));
    assert_eq!(
        y,
        vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 3.0, 3.0, 4.0, 4.0]
    );
}

#[test]
fn matching_mask_keeps_depths_within_a_factor_of_two() {
    let device = Device::flex();
    // (cost volume, teacher): factor 2 exactly is rejected on both sides.
    let m = t4(vec![2.0, 1.0, 1.5, 1.0, 3.0, 1.9], [1, 1, 1, 6], &device);
    let d = t4(vec![1.0, 2.0, 1.0, 1.5, 1.6, 0.9], [1, 1, 1, 6], &device);
    assert_eq!(
        values(matching_mask(m, d)),
        vec![0.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    );
}

#[test]
fn multi_frame_masks_combine_confidence_motion_and_augmentation() {
    let device = Device::flex();
    // Cost volume at 1x2, full resolution 2x4 (factor 2).
    let confidence = t4(vec![1.0, 0.0, 1.0, 1.0], [2, 1, 1, 2], &device);
    let matching = t4(vec![2.0, 2.0, 2.0, 8.0], [2, 1, 1, 2], &device);
    let mono = Tensor::<4>::full([2, 1, 2, 4], 2.5, &device);
    let masks = multi_frame_masks(
        confidence.clone(),
        matching.clone(),
        mono.clone(),
        &[false, true],
        MultiFrameMaskOptions::default(),
    )
    .unwrap();
    // Sample 0: left half confident and 2 vs 2.5 m agree; right half not confident.
    // Sample 1: confident everywhere; 8 vs 2.5 m disagree on the right.
    let trusted = vec![
        1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, //
        1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0,
    ];
    assert_eq!(values(masks.trusted.clone()), trusted);
    // Sample 1 is augmented: no multi-frame reprojection, consistency everywhere.
    let mut reprojection = trusted[..8].to_vec();
    reprojection.extend([0.0; 8]);
    assert_eq!(values(masks.reprojection.clone()), reprojection);
    let consistency: Vec<f32> = reprojection.iter().map(|v| 1.0 - v).collect();
    assert_eq!(values(masks.consistency), consistency);

    // Without motion masking the reprojection is not restricted to the trusted volume.
    let masks = multi_frame_masks(
        confidence.clone(),
        matching.clone(),
        mono.clone(),
        &[false, true],
        MultiFrameMaskOptions {
            motion_masking: false,
            matching_augmentation: true,
        },
    )
    .unwrap();
    assert_eq!(
        values(masks.trusted),
        vec![1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    );
    let mut reprojection = vec![1.0; 8];
    reprojection.extend([0.0; 8]);
    assert_eq!(values(masks.reprojection), reprojection);

    let err = multi_frame_masks(
        confidence,
        matching,
        mono,
        &[false],
        MultiFrameMaskOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("augmented"), "{err}");
}

#[test]
fn consistency_loss_is_the_masked_l1_averaged_over_all_pixels() {
    let device = Device::flex().autodiff();
    let multi = t4(vec![1.0, 2.0, 3.0, 4.0], [1, 1, 1, 4], &device).require_grad();
    let mono = t4(vec![1.5, 2.5, 2.0, 5.0], [1, 1, 1, 4], &device).require_grad();
    let mask = t4(vec![1.0, 1.0, 0.0, 1.0], [1, 1, 1, 4], &device);
    let loss = consistency_loss(multi.clone(), mono.clone(), mask).unwrap();
    // (0.5 + 0.5 + 0 + 1) / 4
    assert!(close(loss.clone().into_scalar(), 0.5, 1e-7));
    let grads = loss.backward();
    assert_eq!(
        values(multi.grad(&grads).unwrap()),
        vec![-0.25, -0.25, 0.0, -0.25]
    );
    // No gradient into the teacher.
    assert!(mono
        .grad(&grads)
        .is_none_or(|g| values(g).iter().all(|&v| v == 0.0)));
}

#[test]
fn masked_mean_and_the_released_automask() {
    let device = Device::flex();
    let v = t4(vec![1.0, 2.0, 3.0, 4.0], [1, 1, 1, 4], &device);
    let m = t4(vec![1.0, 0.0, 1.0, 0.0], [1, 1, 1, 4], &device);
    assert!(close(
        masked_mean(v, m).into_scalar(),
        4.0 / (2.0 + 1e-7),
        1e-6
    ));
    // argmin([warped, identity]) == 0: ties keep the pixel.
    let warped = t4(vec![0.1, 0.2, 0.3], [1, 1, 1, 3], &device);
    let identity = t4(vec![0.2, 0.2, 0.1], [1, 1, 1, 3], &device);
    assert_eq!(values(automask(warped, identity)), vec![1.0, 1.0, 0.0]);
}

/// ε: the distance of a feature to itself, sqrt(1e-9).
const EPS_DIST: f64 = 3.162_277_660_168_379_5e-5;

/// Features `[a, a, c]` with a = (1, 0), c = (0.96, 0.28) (unit, |a − c| = sqrt(0.08)),
/// labels `[0, 0, 1]`, one row. With a 3x3 window (threshold 2), pixels 0 and 1 are anchors
/// (2 positives, 7 negatives: 6 or 7 of them padding at sqrt(2)); pixel 2 has 1 positive.
fn three_pixels(device: &Device) -> (Tensor<4>, Tensor<4>) {
    (
        t4(vec![1.0, 1.0, 0.96, 0.0, 0.0, 0.28], [1, 2, 1, 3], device),
        t4(vec![0.0, 0.0, 1.0], [1, 1, 1, 3], device),
    )
}

#[test]
fn triplet_loss_on_a_hand_computed_case() {
    let device = Device::flex();
    let (features, labels) = three_pixels(&device);
    let near = 0.08f64.sqrt(); // pixel 1's hardest negative: pixel 2
    let config = |isolated, hardest| {
        TripletLossConfig::new()
            .with_scales(vec![0])
            .with_kernel_size(3)
            .with_isolated(isolated)
            .with_hardest_negative(hardest)
    };
    // Isolated + hardest (released): pixel 0: ε + max(0, 0.35 − √2) = ε;
    // pixel 1: ε + (0.35 − 0.2828).
    let loss = config(true, true)
        .compute(std::slice::from_ref(&features), labels.clone())
        .unwrap();
    let expected = EPS_DIST + (0.35 - near) / 2.0;
    assert!(close(loss.into_scalar(), expected, 1e-6), "{expected}");
    // Plain triplet + hardest: pixel 0: max(0, 0.35 + ε − √2) = 0; pixel 1: 0.35 + ε − 0.2828.
    let loss = config(false, true)
        .compute(std::slice::from_ref(&features), labels.clone())
        .unwrap();
    let expected = (0.35 + EPS_DIST - near) / 2.0;
    assert!(close(loss.into_scalar(), expected, 1e-6), "{expected}");
    // Mean negative: pixel 1's is (6√2 + 0.2828) / 7 ≈ 1.25 > margin: only ε remains.
    let loss = config(true, false)
        .compute(std::slice::from_ref(&features), labels.clone())
        .unwrap();
    assert!(close(loss.into_scalar(), EPS_DIST, 1e-6));

    // The same at scale 1: labels at twice the size are read at every 2nd pixel, /2.
    let labels2 = t4(
        vec![0.0, 7.0, 0.0, 7.0, 1.0, 7.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0],
        [1, 1, 2, 6],
        &device,
    );
    let zeros = Tensor::<4>::zeros([1, 2, 2, 6], &device);
    let loss = config(true, true)
        .with_scales(vec![1])
        .compute(&[zeros, features], labels2)
        .unwrap();
    let expected = (EPS_DIST + (0.35 - near) / 2.0) / 2.0;
    assert!(close(loss.into_scalar(), expected, 1e-6), "{expected}");
}

/// TriDepth's `compute_sgt_loss` for one scale, window by window in f64.
fn direct_triplet(
    features: &[f32],
    labels: &[f32],
    [b, c, h, w]: [usize; 4],
    k: usize,
    margin: f64,
    isolated: bool,
    hardest: bool,
) -> f64 {
    let p = (k / 2) as isize;
    let f =
        |bi: usize, ci: usize, y: usize, x: usize| features[((bi * c + ci) * h + y) * w + x] as f64;
    let norm = |bi: usize, y: usize, x: usize| {
        (0..c)
            .map(|ci| f(bi, ci, y, x).powi(2))
            .sum::<f64>()
            .sqrt()
            .max(1e-12)
    };
    let (mut sum, mut count) = (0.0, 0usize);
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                let centre = labels[(bi * h + y) * w + x];
                let (mut pos, mut neg) = (Vec::new(), Vec::new());
                for oy in -p..=p {
                    for ox in -p..=p {
                        let (ny, nx) = (y as isize + oy, x as isize + ox);
                        let inside = ny >= 0 && nx >= 0 && ny < h as isize && nx < w as isize;
                        let (label, cos) = if inside {
                            let (ny, nx) = (ny as usize, nx as usize);
                            let cos: f64 = (0..c)
                                .map(|ci| f(bi, ci, y, x) * f(bi, ci, ny, nx))
                                .sum::<f64>()
                                / (norm(bi, y, x) * norm(bi, ny, nx));
                            (labels[(bi * h + ny) * w + nx], cos)
                        } else {
                            (-1.0, 0.0)
                        };
                        let dist = (2.0 - 2.0 * cos).max(1e-9).sqrt();
                        if label == centre {
                            pos.push(dist)
                        } else {
                            neg.push(dist)
                        }
                    }
                }
                if pos.len() < k - 1 || neg.len() < k - 1 {
                    continue;
                }
                let pd = pos.iter().sum::<f64>() / pos.len() as f64;
                let nd = if hardest {
                    neg.iter().cloned().fold(f64::INFINITY, f64::min)
                } else {
                    neg.iter().sum::<f64>() / neg.len() as f64
                };
                sum += if isolated {
                    pd + (margin - nd).max(0.0)
                } else {
                    (margin + pd - nd).max(0.0)
                };
                count += 1;
            }
        }
    }
    sum / count as f64
}

#[test]
fn triplet_loss_matches_a_direct_window_computation() {
    triplet_matches_direct(Device::flex());
}

/// The triplet case's inputs: features `[2, 4, 6, 7]` and three regions of labels.
fn triplet_case() -> (Vec<f32>, Vec<f32>, [usize; 4]) {
    let (b, c, h, w) = (2, 4, 6, 7);
    // Deterministic pseudo-random features and three regions of labels.
    let features: Vec<f32> = (0..b * c * h * w)
        .map(|i| ((i as f32 * 0.618).fract() - 0.5) * if i % 5 == 0 { 0.2 } else { 1.0 })
        .collect();
    let labels: Vec<f32> = (0..b * h * w)
        .map(|i| {
            let (y, x) = ((i / w) % h, i % w);
            if x + y < 5 {
                3.0
            } else if x > 4 {
                1.0
            } else {
                2.0
            }
        })
        .collect();
    (features, labels, [b, c, h, w])
}

fn triplet_matches_direct(device: Device) {
    let (features, labels, [b, c, h, w]) = triplet_case();
    let ft = t4(features.clone(), [b, c, h, w], &device);
    let lt = t4(labels.clone(), [b, 1, h, w], &device);
    for (isolated, hardest, margin) in [
        (true, true, 0.35),
        (false, true, 0.35),
        (true, false, 0.65),
        (false, false, 1.2),
    ] {
        let loss = TripletLossConfig::new()
            .with_scales(vec![0])
            .with_margin(margin)
            .with_isolated(isolated)
            .with_hardest_negative(hardest)
            .compute(std::slice::from_ref(&ft), lt.clone())
            .unwrap();
        let expected = direct_triplet(
            &features,
            &labels,
            [b, c, h, w],
            5,
            margin,
            isolated,
            hardest,
        );
        let got: f32 = loss.into_scalar();
        // In f32 a unit vector's cosine with itself is 1 − 6e-8, so the self-distance is
        // sqrt(1.2e-7) ≈ 3e-4 instead of sqrt(1e-9): up to ~3e-5 per anchor.
        assert!(
            close(got, expected, 1e-4),
            "isolated {isolated} hardest {hardest}: {got} vs expected {expected}"
        );
    }
}

#[test]
fn triplet_loss_has_gradients_and_refuses_bad_inputs() {
    let device = Device::flex().autodiff();
    let (features, labels) = three_pixels(&device);
    let features = features.require_grad();
    let loss = TripletLossConfig::new()
        .with_scales(vec![0])
        .with_kernel_size(3)
        .compute(std::slice::from_ref(&features), labels.clone())
        .unwrap();
    let grads = loss.backward();
    let grad = values(features.grad(&grads).unwrap());
    assert!(
        grad.iter().all(|v| v.is_finite()) && grad.iter().any(|&v| v != 0.0),
        "{grad:?}"
    );

    let err = TripletLossConfig::new()
        .compute(std::slice::from_ref(&features), labels.clone())
        .unwrap_err();
    assert!(err.to_string().contains("scale 3"), "{err}");
    let err = TripletLossConfig::new()
        .with_kernel_size(4)
        .compute(&[features], labels)
        .unwrap_err();
    assert!(err.to_string().contains("kernel_size"), "{err}");
}

mod framework {
    use burn::prelude::*;
    use scipad_objective::framework::{BranchInputs, FrameworkLossConfig, FrameworkLossInputs};
    use scipad_objective::loss::disp_to_depth;

    const H: usize = 16;
    const W: usize = 32;

    fn frame(shift: f32, device: &Device) -> Tensor<4> {
        let mut v = vec![0f32; 3 * H * W];
        for c in 0..3 {
            for y in 0..H {
                for x in 0..W {
                    let xf = x as f32 - shift;
                    v[(c * H + y) * W + x] =
                        0.5 + 0.3 * (0.7 * xf + 0.4 * y as f32 + c as f32).sin();
                }
            }
        }
        Tensor::from_data(TensorData::new(v, [1, 3, H, W]), device)
    }

    fn eye(device: &Device) -> Tensor<3> {
        let mut m = vec![0f32; 16];
        for i in 0..4 {
            m[i * 5] = 1.0;
        }
        m[3] = 0.1; // a small sideways translation
        Tensor::from_data(TensorData::new(m, [1, 4, 4]), device)
    }

    fn k(device: &Device) -> (Tensor<3>, Tensor<3>) {
        let (f, cx, cy) = (20.0f32, 15.5f32, 7.5f32);
        let k = vec![
            f, 0.0, cx, 0.0, 0.0, f, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let ik = vec![
            1.0 / f,
            0.0,
            -cx / f,
            0.0,
            0.0,
            1.0 / f,
            -cy / f,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        (
            Tensor::from_data(TensorData::new(k, [1, 4, 4]), device),
            Tensor::from_data(TensorData::new(ik, [1, 4, 4]), device),
        )
    }

    fn disps(value: f32, device: &Device) -> Vec<Tensor<4>> {
        (0..4)
            .map(|s| Tensor::full([1, 1, H >> s, W >> s], value, device))
            .collect()
    }

    fn inputs(
        teacher: f32,
        student: f32,
        augmented: bool,
        config: &FrameworkLossConfig,
        device: &Device,
    ) -> FrameworkLossInputs {
        let (k, inv_k) = k(device);
        // The cost volume trusts every pixel and agrees with the teacher.
        let teacher_depth = disp_to_depth(
            Tensor::<4>::full([1, 1, H / 4, W / 4], teacher, device),
            config.min_depth,
            config.max_depth,
        );
        FrameworkLossInputs {
            target: frame(0.0, device),
            target_pyramid: None,
            sources: vec![frame(1.0, device), frame(-1.0, device)],
            k,
            inv_k,
            transforms: vec![eye(device), eye(device)],
            teacher: BranchInputs {
                disparities: disps(teacher, device),
                features: None,
            },
            student: BranchInputs {
                disparities: disps(student, device),
                features: None,
            },
            confidence: Tensor::ones([1, 1, H / 4, W / 4], device),
            matching_depth: teacher_depth,
            augmented: vec![augmented],
            labels: None,
        }
    }

    fn scalar(t: Tensor<1>) -> f64 {
        t.into_scalar::<f32>() as f64
    }

    #[test]
    fn identical_branches_share_the_photometric_term_and_need_no_consistency() {
        let device = Device::flex();
        let config = FrameworkLossConfig::scipad_release().with_automask(false);
        let out = config
            .compute(inputs(0.3, 0.3, false, &config, &device))
            .unwrap();
        let (t, s) = (
            scalar(out.teacher_photometric),
            scalar(out.student_photometric),
        );
        assert!(t > 0.0 && (t - s).abs() < 1e-6 * t.max(1.0), "{t} vs {s}");
        assert_eq!(scalar(out.consistency), 0.0);
        assert!((scalar(out.multi_frame_fraction) - 1.0).abs() < 1e-6);
        assert!(
            (scalar(out.total) - 2.0 * t).abs() < 1e-5,
            "no smoothness, no triplet"
        );
    }

    #[test]
    fn an_augmented_sample_gets_only_the_consistency_loss() {
        let device = Device::flex();
        let (dt, ds) = (0.25f32, 0.5f32);
        for (config, scale_sum) in [
            // 1 + 1/2 + 1/4 + 1/8 (SCIPaD's release) and the mean over 4 scales (ManyDepth).
            (FrameworkLossConfig::scipad_release(), 1.875),
            (
                FrameworkLossConfig::manydepth().with_smoothness_weight(0.0),
                1.0,
            ),
        ] {
            let out = config
                .compute(inputs(dt, ds, true, &config, &device))
                .unwrap();
            let depth = |d: f32| {
                1.0 / (1.0 / config.max_depth
                    + (1.0 / config.min_depth - 1.0 / config.max_depth) * d as f64)
            };
            let expected = (depth(ds) - depth(dt)).abs() * scale_sum;
            assert_eq!(scalar(out.student_photometric), 0.0);
            assert_eq!(scalar(out.multi_frame_fraction), 0.0);
            let got = scalar(out.consistency);
            assert!(
                (got - expected).abs() < 1e-4 * expected,
                "{got} vs {expected}"
            );
            assert!((scalar(out.student) - got).abs() < 1e-6 * got.max(1.0));
        }
    }

    #[test]
    fn the_student_does_not_move_the_pose() {
        let device = Device::flex().autodiff();
        let config = FrameworkLossConfig::scipad_release().with_train_teacher(false);
        let mut inputs = inputs(0.3, 0.4, false, &config, &device);
        let t = eye(&device).require_grad();
        inputs.transforms = vec![t.clone(), t.clone()];
        let student = inputs.student.disparities[0].clone().require_grad();
        inputs.student.disparities[0] = student.clone();
        let out = config.compute(inputs).unwrap();
        let grads = out.total.backward();
        assert!(student.grad(&grads).is_some(), "the student is trained");
        assert!(t
            .grad(&grads)
            .is_none_or(|g| g.into_data().iter::<f32>().all(|v| v == 0.0)));
    }

    /// The student's terms (reprojection, consistency) do not reach the teacher: the
    /// teacher's disparities get no gradient from the student's loss alone, for a sample
    /// with the reprojection term and for an augmented one (consistency only, the depths
    /// apart), with and without auto-masking.
    #[test]
    fn the_student_does_not_move_the_teacher() {
        let device = Device::flex().autodiff();
        for (automask, augmented) in [(true, false), (false, false), (true, true), (false, true)] {
            let config = FrameworkLossConfig::scipad_release()
                .with_automask(automask)
                .with_train_teacher(false);
            let mut inputs = inputs(0.3, 0.5, augmented, &config, &device);
            let teacher: Vec<Tensor<4>> = inputs
                .teacher
                .disparities
                .iter()
                .map(|d| d.clone().require_grad())
                .collect();
            inputs.teacher.disparities = teacher.clone();
            let student = inputs.student.disparities[0].clone().require_grad();
            inputs.student.disparities[0] = student.clone();
            let out = config.compute(inputs).unwrap();
            if augmented {
                assert!(
                    scalar(out.consistency.clone()) > 0.0,
                    "the consistency term is on"
                );
            }
            let grads = out.student.backward();
            assert!(student.grad(&grads).is_some(), "the student is trained");
            for (s, d) in teacher.iter().enumerate() {
                assert!(
                    d.grad(&grads)
                        .is_none_or(|g| g.into_data().iter::<f32>().all(|v| v == 0.0)),
                    "automask {automask}, augmented {augmented}: the student's loss moved the teacher's scale {s}"
                );
            }
        }
    }
}

/// cubecl's CPU runtime runs CUDA's fusion compiler and kernel IR: SCIPaD's framework, whose
/// teacher also trains on the triplet loss, diverged on CUDA and not on flex (BENCHMARKS.md,
/// session 21). Both pass (session 22: the divergence was the cost volume's grid, see
/// `scipad-model/tests/manydepth.rs`). Not in CI (a second burn build); with the release
/// build of `backend_agreement --features cpu` already there: `cargo test --release -p
/// scipad-objective -p scipad-dist --features scipad-dist/cpu,scipad-objective/cpu --test
/// multiframe fused`.
#[cfg(feature = "cpu")]
mod fused {
    use super::*;

    #[test]
    fn triplet_loss_matches_a_direct_window_computation_on_the_fused_cpu_backend() {
        triplet_matches_direct(Device::cpu());
    }

    /// The gradient of the triplet loss (3 scales) and the consistency loss to their inputs.
    fn gradients(device: Device) -> Vec<f32> {
        let (features, labels, shape) = triplet_case();
        let [b, _, h, w] = shape;
        let ft = t4(features.clone(), shape, &device).require_grad();
        let lt = t4(labels, [b, 1, h, w], &device);
        let triplet = TripletLossConfig::new()
            .with_scales(vec![0])
            .compute(std::slice::from_ref(&ft), lt)
            .unwrap();
        let multi = t4(features[..b * h * w].to_vec(), [b, 1, h, w], &device)
            .abs()
            .add_scalar(0.5)
            .require_grad();
        let mono = t4(
            features[b * h * w..2 * b * h * w].to_vec(),
            [b, 1, h, w],
            &device,
        )
        .abs()
        .add_scalar(0.5);
        let mask = mono.clone().greater_elem(0.7).float();
        let cons = consistency_loss(multi.clone(), mono, mask).unwrap();
        let grads = (triplet + cons).backward();
        let mut out = values(ft.grad(&grads).unwrap());
        out.extend(values(multi.grad(&grads).unwrap()));
        out
    }

    #[test]
    fn triplet_and_consistency_gradients_agree_with_flex_under_fusion() {
        let reference = gradients(Device::flex().autodiff());
        let fused = gradients(Device::cpu().autodiff());
        let norm = reference.iter().map(|v| v * v).sum::<f32>().sqrt();
        let diff = reference
            .iter()
            .zip(&fused)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            .sqrt();
        eprintln!("gradients: |flex| {norm:e}, |fused - flex| {diff:e}");
        assert!(norm > 0.0 && diff <= 1e-4 * norm, "{diff:e} of {norm:e}");
    }
}
