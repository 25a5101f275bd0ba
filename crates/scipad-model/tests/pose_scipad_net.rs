//! The SCIPaD PoseNet at the tiny size: shapes at every level, size checks, frame roles, the
//! frozen branch, gradient coverage, every ablation and released-code switch, and a
//! forward+backward pass on flex and ndarray.

mod pose_scipad_common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use pose_scipad_common::{tensor4, values, Rng};
use scipad_geometry::camera::inverse_intrinsics_matrix;
use scipad_model::params::gradient_coverage;
use scipad_model::pose_scipad::{
    ScipadPoseError, ScipadPoseInput, ScipadPoseNet, ScipadPoseNetConfig, SourceFrame,
    TableVAblation,
};

const H: usize = 64;
const W: usize = 96;

fn uniform4(rng: &mut Rng, shape: [usize; 4], lo: f32, hi: f32, device: &Device) -> Tensor<4> {
    let n = shape.iter().product();
    tensor4(
        (0..n).map(|_| lo + (hi - lo) * rng.uniform()).collect(),
        shape,
        device,
    )
}

/// Two frames, a depth map and inverse intrinsics for a batch of `b` at `h x w`.
fn inputs(
    seed: u64,
    b: usize,
    h: usize,
    w: usize,
    device: &Device,
) -> (Tensor<4>, Tensor<4>, Tensor<4>, Tensor<3>) {
    let mut rng = Rng::new(seed);
    let f0 = uniform4(&mut rng, [b, 3, h, w], 0.0, 1.0, device);
    let fs = uniform4(&mut rng, [b, 3, h, w], 0.0, 1.0, device);
    let depth = uniform4(&mut rng, [b, 1, h, w], 1.0, 20.0, device);
    let inv_k = inverse_intrinsics_matrix(
        0.58 * w as f32,
        1.92 * h as f32,
        0.5 * w as f32,
        0.5 * h as f32,
        device,
    )
    .repeat_dim(0, b);
    (f0, fs, depth, inv_k)
}

fn input(seed: u64, b: usize, source_frame: SourceFrame, device: &Device) -> ScipadPoseInput {
    let (frame0, source, depth0, inv_k) = inputs(seed, b, H, W, device);
    ScipadPoseInput {
        frame0,
        source,
        source_frame,
        depth0,
        inv_k,
    }
}

fn pose_loss(net: &ScipadPoseNet, input: ScipadPoseInput) -> Tensor<1> {
    let out = net.forward(input).expect("valid input");
    out.pose.axisangle.powi_scalar(2).sum() + out.pose.translation.sum()
}

/// Opens the HPEI gates (initialised at 0, where no gradient reaches the positional path's
/// parameters), so that a gradient test can see every parameter.
fn open_gates(mut net: ScipadPoseNet, device: &Device) -> ScipadPoseNet {
    if let Some(hpei) = net.hpei.as_mut() {
        if hpei.gates.is_some() {
            hpei.gates = Some(Param::from_tensor(Tensor::from_floats(
                [0.3, 0.5, 0.7],
                device,
            )));
        }
    }
    net
}

#[test]
fn shapes_at_every_level() {
    let device = Device::flex();
    let net = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    let b = 2;
    let d = net
        .forward_detailed(input(1, b, SourceFrame::Next, &device))
        .unwrap();
    // Tiny: ResNet-18 stages 16/32/64/128, embedding 24.
    let semantic = d.semantic.expect("semantic branch");
    for (i, (f, c)) in semantic.iter().zip([16, 32, 64, 128]).enumerate() {
        let s = 4 << i;
        assert_eq!(f.dims(), [b, c, H / s, W / s], "semantic level {i}");
    }
    let flows = d.flows.expect("CAFFE");
    let points = d.points.expect("points");
    let positional = d.positional.expect("PCA");
    for i in 0..3 {
        let s = 4 << i;
        assert_eq!(flows[i].flow.dims(), [b, 2, H / s, W / s], "flow level {i}");
        assert_eq!(
            flows[i].confidence.dims(),
            [b, 1, H / s, W / s],
            "confidence level {i}"
        );
        assert_eq!(points[i].dims(), [b, 3, H / s, W / s], "points level {i}");
        assert_eq!(
            positional[i].dims(),
            [b, 24, H / s, W / s],
            "positional level {i}"
        );
    }
    assert_eq!(d.fused.dims(), [b, 128, H / 32, W / 32]);
    assert_eq!(d.output.pose.axisangle.dims(), [b, 1, 3]);
    assert_eq!(d.output.pose.translation.dims(), [b, 1, 3]);
    assert!(!d.output.invert);
    let out = net
        .forward(input(1, b, SourceFrame::Previous, &device))
        .unwrap();
    assert!(
        out.invert,
        "the transform of a preceding source frame is inverted"
    );
}

#[test]
fn sizes_not_multiple_of_32_are_rejected() {
    let device = Device::flex();
    let net = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    for (h, w) in [(48, 96), (64, 80), (64, 100)] {
        let (frame0, source, depth0, inv_k) = inputs(2, 1, h, w, &device);
        let err = net
            .forward(ScipadPoseInput {
                frame0,
                source,
                source_frame: SourceFrame::Next,
                depth0,
                inv_k,
            })
            .unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, ScipadPoseError::Input(_)), "{h}x{w}: {msg}");
        assert!(
            msg.contains(&format!("{h}x{w}")) && msg.contains("32"),
            "{msg}"
        );
    }
    // Mismatched frames and a bad depth are named.
    let (frame0, _, depth0, inv_k) = inputs(2, 1, H, W, &device);
    let (_, source, _, _) = inputs(3, 1, H, 2 * W, &device);
    let err = net
        .forward(ScipadPoseInput {
            frame0: frame0.clone(),
            source,
            source_frame: SourceFrame::Next,
            depth0,
            inv_k: inv_k.clone(),
        })
        .unwrap_err();
    assert!(err.to_string().contains("source"), "{err}");
    let err = net
        .forward(ScipadPoseInput {
            frame0: frame0.clone(),
            source: frame0.clone(),
            source_frame: SourceFrame::Next,
            depth0: Tensor::zeros([1, 1, H / 2, W], &device),
            inv_k,
        })
        .unwrap_err();
    assert!(err.to_string().contains("depth"), "{err}");
}

fn max_abs_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
    values(a)
        .iter()
        .zip(values(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn frame0_features_computed_once_give_the_same_poses() {
    let device = Device::flex();
    for backward_query in [false, true] {
        // Gates open: at their initial 0 the frozen branch would not reach the pose at all.
        let net = open_gates(
            ScipadPoseNetConfig::tiny()
                .with_released_backward_query(backward_query)
                .init(&device)
                .unwrap(),
            &device,
        );
        let (frame0, next, depth0, inv_k) = inputs(6, 2, H, W, &device);
        let (_, previous, _, _) = inputs(7, 2, H, W, &device);
        let cached = net
            .frame0_features(frame0.clone())
            .unwrap()
            .expect("a frozen branch");
        for (source, s) in [(next, SourceFrame::Next), (previous, SourceFrame::Previous)] {
            let input = ScipadPoseInput {
                frame0: frame0.clone(),
                source,
                source_frame: s,
                depth0: depth0.clone(),
                inv_k: inv_k.clone(),
            };
            let plain = net.forward(input.clone()).unwrap().pose;
            let shared = net.forward_with(input, Some(&cached)).unwrap().pose;
            for (a, b) in [
                (plain.axisangle, shared.axisangle),
                (plain.translation, shared.translation),
            ] {
                assert_eq!(
                    max_abs_diff(a.unsqueeze(), b.unsqueeze()),
                    0.0,
                    "{s:?}, backward_query {backward_query}"
                );
            }
        }
        // The features are used: another frame's features move the pose.
        let (other, source, _, _) = inputs(10, 2, H, W, &device);
        let other = net.frame0_features(other).unwrap().unwrap();
        let input = ScipadPoseInput {
            frame0: frame0.clone(),
            source,
            source_frame: SourceFrame::Next,
            depth0: depth0.clone(),
            inv_k: inv_k.clone(),
        };
        let a = net.forward(input.clone()).unwrap().pose.translation;
        let b = net
            .forward_with(input, Some(&other))
            .unwrap()
            .pose
            .translation;
        assert!(max_abs_diff(a.unsqueeze(), b.unsqueeze()) > 0.0);
        // Features of another batch size are refused, not broadcast.
        let (one, _, _, _) = inputs(8, 1, H, W, &device);
        let wrong = net.frame0_features(one).unwrap().unwrap();
        let (f0, src, d, ik) = inputs(9, 2, H, W, &device);
        let input = ScipadPoseInput {
            frame0: f0,
            source: src,
            source_frame: SourceFrame::Next,
            depth0: d,
            inv_k: ik,
        };
        let err = net.forward_with(input, Some(&wrong)).unwrap_err();
        assert!(err.to_string().contains("frame0_features"), "{err}");
    }
}

#[test]
fn frame_roles_follow_temporal_order_and_the_frame0_query() {
    let device = Device::flex();
    let net = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    let (a, bf, depth, inv_k) = inputs(4, 1, H, W, &device);
    let run = |net: &ScipadPoseNet, frame0: &Tensor<4>, source: &Tensor<4>, s| {
        net.forward_detailed(ScipadPoseInput {
            frame0: frame0.clone(),
            source: source.clone(),
            source_frame: s,
            depth0: depth.clone(),
            inv_k: inv_k.clone(),
        })
        .unwrap()
    };
    // Pair (frame0 = B, frame -1 = A) and pair (frame0 = A, frame +1 = B) are the same
    // temporal sequence A, B: the semantic branch sees the same 6-channel input.
    let backward = run(&net, &bf, &a, SourceFrame::Previous);
    let forward = run(&net, &a, &bf, SourceFrame::Next);
    let (sb, sf) = (backward.semantic.unwrap(), forward.semantic.unwrap());
    assert!(max_abs_diff(sb[3].clone(), sf[3].clone()) < 1e-6);
    // CAFFE's query is frame 0 in both: the flows differ (B->A against A->B).
    let (fb, ff) = (backward.flows.unwrap(), forward.flows.unwrap());
    assert!(max_abs_diff(fb[0].flow.clone(), ff[0].flow.clone()) > 1e-4);
    // Released switch: frame -1 is the query of the backward pair, so the flows coincide.
    let released = ScipadPoseNetConfig::tiny()
        .with_released_backward_query(true)
        .init(&device)
        .unwrap();
    let released = net_with_same_weights(released, &net);
    let rb = run(&released, &bf, &a, SourceFrame::Previous)
        .flows
        .unwrap();
    for i in 0..3 {
        assert!(
            max_abs_diff(rb[i].flow.clone(), ff[i].flow.clone()) < 1e-6,
            "level {i}"
        );
    }
}

/// `target` with the parameters of `source` (same architecture).
fn net_with_same_weights(target: ScipadPoseNet, source: &ScipadPoseNet) -> ScipadPoseNet {
    target.load_record(source.clone().into_record())
}

/// Every float the module holds (parameters and BatchNorm running statistics), in visit order.
#[derive(Default)]
struct Snapshot(Vec<Vec<f32>>);
impl ModuleVisitor for Snapshot {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(
            param
                .val()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap(),
        );
    }
}
/// `valid()` first: it syncs BatchNorm's running statistics (updated lazily per thread).
fn snapshot<M: Module>(m: &M) -> Vec<Vec<f32>> {
    let mut s = Snapshot::default();
    m.valid().visit(&mut s);
    s.0
}

#[test]
fn frozen_branch_is_the_same_in_training_and_evaluation_and_keeps_its_statistics() {
    let device = Device::flex().autodiff();
    let net = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    let frozen = net.frozen.as_ref().unwrap();
    let before = snapshot(&frozen.encoder);
    assert!(
        before.len() > 100,
        "the ResNet-50 has BatchNorm statistics and weights"
    );

    let (image, _, _, _) = inputs(5, 2, H, W, &device);
    let train = frozen.forward(image.clone()).unwrap();
    // A full training step (forward + backward) of the whole network, twice.
    for seed in 0..2 {
        let _ = pose_loss(&net, input(6 + seed, 2, SourceFrame::Next, &device)).backward();
    }
    let eval_net = net.valid();
    let eval = eval_net
        .frozen
        .as_ref()
        .unwrap()
        .forward(image.clone().inner())
        .unwrap();
    for i in 0..3 {
        assert!(
            !train[i].is_tracked(),
            "level {i}: frozen features carry no graph"
        );
        assert_eq!(
            values(train[i].clone()),
            values(eval[i].clone()),
            "level {i}"
        );
    }
    assert_eq!(
        before,
        snapshot(&net.frozen.as_ref().unwrap().encoder),
        "running stats changed"
    );

    // The released switch really trains its BatchNorm statistics (so the check above can fail).
    let released = ScipadPoseNetConfig::tiny()
        .with_released_frozen_batchnorm_training(true)
        .init(&device)
        .unwrap();
    let before = snapshot(&released.frozen.as_ref().unwrap().encoder);
    let _ = released.frozen.as_ref().unwrap().forward(image).unwrap();
    assert_ne!(before, snapshot(&released.frozen.as_ref().unwrap().encoder));
}

fn check_gradients(config: ScipadPoseNetConfig, device: &Device, name: &str) {
    check_gradients_except(config, device, name, &[]);
}

/// As [`check_gradients`], but `exempt` parameters may legitimately get a zero gradient
/// (e.g. the first point-embedding conv's weight when the released code feeds zero points:
/// d(loss)/dW = input × upstream = 0 there, while its bias still learns).
fn check_gradients_except(
    config: ScipadPoseNetConfig,
    device: &Device,
    name: &str,
    exempt: &[&str],
) {
    let net = open_gates(config.init(device).unwrap(), device);
    let mut inp = input(8, 2, SourceFrame::Previous, device);
    inp.depth0 = inp.depth0.require_grad();
    let depth = inp.depth0.clone();
    let grads = pose_loss(&net, inp).backward();
    let mut coverage = gradient_coverage(&net, &grads);
    for e in exempt {
        let before = coverage.trainable_without_grad.len();
        coverage.trainable_without_grad.retain(|p| p != e);
        assert_eq!(
            before,
            coverage.trainable_without_grad.len() + 1,
            "{name}: `{e}` was expected to get no gradient"
        );
    }
    assert!(coverage.is_complete(), "{name}: {coverage:?}");
    assert!(coverage.trainable > 0, "{name}");
    // Depth points are detached by default: no gradient from the PoseNet into the DepthNet.
    assert!(
        depth.grad(&grads).is_none(),
        "{name}: depth received a gradient"
    );
}

#[test]
fn gradients_reach_every_trainable_parameter_and_not_the_frozen_branch() {
    let device = Device::flex().autodiff();
    check_gradients(ScipadPoseNetConfig::tiny(), &device, "default");
    let net = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    let coverage = gradient_coverage(
        &net,
        &pose_loss(
            &open_gates(net.clone(), &device),
            input(9, 2, SourceFrame::Next, &device),
        )
        .backward(),
    );
    // The frozen ResNet-50 (conv1, bn1, 13 blocks) is counted as frozen, not trainable.
    assert!(coverage.frozen > 100, "{coverage:?}");
}

#[test]
fn depth_gradient_flows_when_points_are_not_detached() {
    let device = Device::flex().autodiff();
    let net = open_gates(
        ScipadPoseNetConfig::tiny()
            .with_detach_points(false)
            .init(&device)
            .unwrap(),
        &device,
    );
    let mut inp = input(10, 2, SourceFrame::Next, &device);
    inp.depth0 = inp.depth0.require_grad();
    let depth = inp.depth0.clone();
    let grads = pose_loss(&net, inp).backward();
    let g = values(depth.grad(&grads).expect("depth gradient"));
    assert!(g.iter().any(|v| *v != 0.0));
}

#[test]
fn every_table_v_ablation_builds_runs_and_trains() {
    let device = Device::flex().autodiff();
    for ablation in TableVAblation::ALL {
        let config = ablation.apply(ScipadPoseNetConfig::tiny());
        check_gradients(config, &device, ablation.name());
        assert_eq!(TableVAblation::parse(ablation.name()).unwrap(), ablation);
    }
    assert!(TableVAblation::parse("no-such-row")
        .unwrap_err()
        .to_string()
        .contains("decode-semantic-only"));
}

#[test]
fn ablations_change_the_architecture_they_name() {
    let device = Device::flex();
    let build = |a: TableVAblation| a.apply(ScipadPoseNetConfig::tiny()).init(&device).unwrap();
    assert!(build(TableVAblation::DecodeSemanticOnly).frozen.is_none());
    assert!(build(TableVAblation::DecodeSemanticOnly).hpei.is_none());
    assert!(build(TableVAblation::DecodePositionalOnly)
        .semantic
        .is_none());
    assert!(build(TableVAblation::WithoutGating)
        .hpei
        .unwrap()
        .gates
        .is_none());
    assert!(build(TableVAblation::SharedEmbedding)
        .pca
        .unwrap()
        .points
        .is_none());
    assert!(build(TableVAblation::WithoutDepthPoints)
        .pca
        .unwrap()
        .points
        .is_none());
    let default = ScipadPoseNetConfig::tiny().init(&device).unwrap();
    assert!(default.pca.as_ref().unwrap().points.is_some());
    assert_eq!(
        default
            .hpei
            .as_ref()
            .unwrap()
            .gates
            .as_ref()
            .unwrap()
            .val()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap(),
        vec![0.0; 3]
    );
    // Unfrozen: the feature-flow backbone's parameters become trainable.
    let unfrozen = scipad_model::params::count_parameters(&build(TableVAblation::UnfrozenBackbone));
    let frozen = scipad_model::params::count_parameters(&default);
    assert_eq!(unfrozen.frozen, 0);
    assert_eq!(unfrozen.trainable, frozen.trainable + frozen.frozen);
}

#[test]
fn released_switches_build_and_run() {
    let device = Device::flex().autodiff();
    let configs = [
        (
            "frozen BN training",
            ScipadPoseNetConfig::tiny().with_released_frozen_batchnorm_training(true),
        ),
        (
            "strip last ReLUs",
            ScipadPoseNetConfig::tiny().with_released_strip_last_block_relus(true),
        ),
        (
            "batch min-max",
            ScipadPoseNetConfig::tiny().with_released_batch_min_max(true),
        ),
        (
            "zero points",
            ScipadPoseNetConfig::tiny().with_released_zero_points(true),
        ),
        (
            "backward query",
            ScipadPoseNetConfig::tiny().with_released_backward_query(true),
        ),
    ];
    for (name, config) in configs {
        if name == "zero points" {
            check_gradients_except(config, &device, name, &["pca.points.conv1.weight"]);
        } else {
            check_gradients(config, &device, name);
        }
    }
    // Stripping the last-block ReLUs lets CAFFE see negative feature values.
    let net = ScipadPoseNetConfig::tiny()
        .with_released_strip_last_block_relus(true)
        .init(&Device::flex())
        .unwrap();
    let (image, _, _, _) = inputs(11, 1, H, W, &Device::flex());
    let f = net.frozen.as_ref().unwrap().forward(image.clone()).unwrap();
    assert!(values(f[0].clone()).iter().any(|v| *v < 0.0));
    let plain = ScipadPoseNetConfig::tiny().init(&Device::flex()).unwrap();
    let f = plain.frozen.as_ref().unwrap().forward(image).unwrap();
    assert!(values(f[0].clone()).iter().all(|v| *v >= 0.0));
}

#[test]
fn invalid_configurations_are_rejected() {
    let device = Device::flex();
    let cases = [
        ScipadPoseNetConfig::tiny().with_windows([9, 4, 3]),
        ScipadPoseNetConfig::tiny().with_temperature(0.0),
        ScipadPoseNetConfig::tiny()
            .with_decode_semantic_only(true)
            .with_decode_positional_only(true),
        ScipadPoseNetConfig::tiny()
            .with_without_feature_flow(true)
            .with_without_absolute_position(true)
            .with_without_depth_points(true),
    ];
    for config in cases {
        assert!(config.init(&device).is_err(), "{config:?}");
    }
}

fn forward_backward(device: Device) {
    let device = device.autodiff();
    let net = open_gates(ScipadPoseNetConfig::tiny().init(&device).unwrap(), &device);
    let loss = pose_loss(&net, input(12, 2, SourceFrame::Next, &device));
    let value = values(loss.clone())[0];
    assert!(value.is_finite());
    let coverage = gradient_coverage(&net, &loss.backward());
    assert!(coverage.is_complete(), "{coverage:?}");
}

#[test]
fn forward_backward_on_flex() {
    forward_backward(Device::flex());
}

#[test]
fn forward_backward_on_ndarray() {
    #[allow(deprecated)] // ndarray is deprecated upstream but still a supported backend here
    forward_backward(Device::ndarray());
}
