//! The parts of the SCIPaD PoseNet on their own: PCA normalisation and positions, the HPEI's
//! downsampling and gates, the point-cloud pyramid and the decoder.

mod pose_scipad_common;

use burn::module::Param;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use pose_scipad_common::{randn4, tensor4, values, Rng};
use scipad_geometry::camera::inverse_intrinsics_matrix;
use scipad_geometry::resize::resize_bilinear;
use scipad_model::pose_scipad::decoder::ScipadPoseDecoder;
use scipad_model::pose_scipad::hpei::{Hpei, HpeiMode};
use scipad_model::pose_scipad::pca::{absolute_positions, min_max_normalize, PcaConfig};
use scipad_model::pose_scipad::points::point_cloud_pyramid;

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

#[test]
fn absolute_positions_are_row_then_column_in_minus_one_to_one() {
    let p = values(absolute_positions(2, 4, &Device::flex()));
    // Channel 0: 2 * row / h - 1; channel 1: 2 * col / w - 1.
    assert_eq!(&p[..8], &[-1.0, -1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(&p[8..], &[-1.0, -0.5, 0.0, 0.5, -1.0, -0.5, 0.0, 0.5]);
}

#[test]
fn min_max_is_per_sample_by_default_and_over_the_batch_when_released() {
    let device = Device::flex();
    // Sample 0 spans [0, 2], sample 1 spans [10, 20].
    let x = tensor4(
        vec![0.0, 1.0, 2.0, 2.0, 10.0, 15.0, 20.0, 10.0],
        [2, 2, 1, 2],
        &device,
    );
    let per_sample = values(min_max_normalize(x.clone(), true));
    assert!(
        close(&per_sample, &[0.0, 0.5, 1.0, 1.0, 0.0, 0.5, 1.0, 0.0], 1e-6),
        "{per_sample:?}"
    );
    let batch = values(min_max_normalize(x, false));
    assert!(
        close(&batch, &[0.0, 0.05, 0.1, 0.1, 0.5, 0.75, 1.0, 0.5], 1e-6),
        "{batch:?}"
    );
}

#[test]
fn pca_output_of_a_sample_does_not_depend_on_the_others() {
    let device = Device::flex(); // inference: BatchNorm uses running statistics
    let mut rng = Rng::new(1);
    let (h, w) = (4, 6);
    let flow = randn4(&mut rng, [2, 2, h, w], &device);
    let conf = randn4(&mut rng, [2, 1, h, w], &device);
    let points = randn4(&mut rng, [2, 3, h, w], &device);
    let first = |t: &Tensor<4>| t.clone().slice([0..1, 0..t.dims()[1], 0..h, 0..w]);
    for (batch_min_max, independent) in [(false, true), (true, false)] {
        let pca = PcaConfig::new()
            .with_embed_dim(8)
            .with_batch_min_max(batch_min_max)
            .init(&device)
            .unwrap();
        let together = values(first(&pca.forward(
            flow.clone(),
            conf.clone(),
            points.clone(),
        )));
        let alone = values(pca.forward(first(&flow), first(&conf), first(&points)));
        assert_eq!(
            close(&together, &alone, 1e-5),
            independent,
            "batch_min_max = {batch_min_max}"
        );
    }
}

#[test]
fn pca_terms_follow_eq_8() {
    let device = Device::flex();
    let mut rng = Rng::new(2);
    let (h, w) = (4, 6);
    let flow = randn4(&mut rng, [1, 2, h, w], &device);
    let conf = randn4(&mut rng, [1, 1, h, w], &device);
    let points = randn4(&mut rng, [1, 3, h, w], &device);
    let pca = PcaConfig::new().with_embed_dim(8).init(&device).unwrap();
    let f = |x: Tensor<4>| pca.position.forward(x);
    let g = |x: Tensor<4>| pca.points.as_ref().unwrap().forward(x);
    let expected = (f(min_max_normalize(flow.clone(), true))
        + f(absolute_positions(h, w, &device)))
        * conf.clone()
        + g(min_max_normalize(points.clone(), true));
    let got = pca.forward(flow.clone(), conf.clone(), points.clone());
    assert!(close(&values(got), &values(expected), 1e-5));

    // Without confidence the same terms are summed unweighted; the shared embedding pads the
    // 2-channel clues with a zero third channel.
    let shared = PcaConfig::new()
        .with_embed_dim(8)
        .with_shared_embedding(true)
        .init(&device)
        .unwrap();
    let pad = |x: Tensor<4>| Tensor::cat(vec![x, Tensor::zeros([1, 1, h, w], &device)], 1);
    let f3 = |x: Tensor<4>| shared.position.forward(x);
    let expected = (f3(pad(min_max_normalize(flow.clone(), true)))
        + f3(pad(absolute_positions(h, w, &device))))
        * conf.clone()
        + f3(min_max_normalize(points.clone(), true));
    assert!(close(
        &values(shared.forward(flow, conf, points)),
        &values(expected),
        1e-5
    ));
}

#[test]
fn hpei_downsampling_equals_bilinear_half_without_corner_alignment() {
    // The released F.interpolate(scale_factor=0.5, mode="bilinear") on even sizes.
    let device = Device::flex();
    let mut rng = Rng::new(3);
    let x = randn4(&mut rng, [2, 3, 8, 12], &device);
    let hpei = Hpei::new([4, 4, 4, 4], 4, HpeiMode::Gated, &device);
    let pooled = values(hpei.down.forward(x.clone()));
    let bilinear = values(resize_bilinear(x, [4, 6], false).unwrap());
    assert!(close(&pooled, &bilinear, 1e-6));
}

#[test]
fn hpei_gates_start_closed_and_open_the_positional_path() {
    let device = Device::flex();
    let mut rng = Rng::new(4);
    let (h, w) = (32, 32);
    let c = [4, 8, 16, 32];
    let semantic: [Tensor<4>; 4] =
        core::array::from_fn(|i| randn4(&mut rng, [1, c[i], h >> i, w >> i], &device));
    let pos_a: [Tensor<4>; 3] =
        core::array::from_fn(|i| randn4(&mut rng, [1, 6, h >> i, w >> i], &device));
    let pos_b: [Tensor<4>; 3] =
        core::array::from_fn(|i| randn4(&mut rng, [1, 6, h >> i, w >> i], &device));
    let mut hpei = Hpei::new(c, 6, HpeiMode::Gated, &device);
    let out_a = values(hpei.forward(Some(semantic.clone()), pos_a.clone()));
    let out_b = values(hpei.forward(Some(semantic.clone()), pos_b.clone()));
    assert_eq!(
        out_a, out_b,
        "gates at 0: positional embeddings are ignored"
    );
    assert_eq!(
        hpei.forward(Some(semantic.clone()), pos_a.clone()).dims(),
        [1, 32, h / 8, w / 8]
    );

    hpei.gates = Some(Param::from_tensor(Tensor::from_floats(
        [0.5, 0.5, 0.5],
        &device,
    )));
    let out_a = values(hpei.forward(Some(semantic.clone()), pos_a.clone()));
    let out_b = values(hpei.forward(Some(semantic.clone()), pos_b));
    assert!(!close(&out_a, &out_b, 1e-6));

    // Eq. 9 by hand at gate 1 for level 1 only: with gates (1, 0, 0) the first level sees only
    // reduce(F_p), the others only F_s.
    hpei.gates = Some(Param::from_tensor(Tensor::from_floats(
        [1.0, 0.0, 0.0],
        &device,
    )));
    let f1 = hpei.down.forward(relu(
        hpei.convs[0].forward(hpei.reduce[0].forward(pos_a[0].clone())),
    ));
    let f2 = hpei
        .down
        .forward(relu(hpei.convs[1].forward(semantic[1].clone() + f1)));
    let f3 = hpei
        .down
        .forward(relu(hpei.convs[2].forward(semantic[2].clone() + f2)));
    let expected = values(semantic[3].clone() + f3);
    assert!(close(
        &values(hpei.forward(Some(semantic), pos_a)),
        &expected,
        1e-5
    ));
}

#[test]
fn point_cloud_pyramid_back_projects_and_resizes_with_aligned_corners() {
    let device = Device::flex();
    let (h, w) = (32, 64);
    let (fx, fy, cx, cy) = (40.0f32, 30.0f32, 31.5f32, 15.5f32);
    let inv_k = inverse_intrinsics_matrix(fx, fy, cx, cy, &device);
    let z = 5.0f32;
    let depth = Tensor::<4>::full([1, 1, h, w], z, &device);
    let sizes = [[8, 16], [4, 8], [2, 4]];
    let levels = point_cloud_pyramid(depth, inv_k, sizes, true).unwrap();
    for (level, [lh, lw]) in levels.into_iter().zip(sizes) {
        assert_eq!(level.dims(), [1, 3, lh, lw]);
        let v = values(level);
        for i in 0..lh {
            for j in 0..lw {
                // Align-corners true: level pixel (i, j) samples full-res (i (H-1)/(h-1), j (W-1)/(w-1)).
                let v_src = i as f32 * (h - 1) as f32 / (lh - 1) as f32;
                let u_src = j as f32 * (w - 1) as f32 / (lw - 1) as f32;
                let expected = [z * (u_src - cx) / fx, z * (v_src - cy) / fy, z];
                for (c, e) in expected.iter().enumerate() {
                    let got = v[(c * lh + i) * lw + j];
                    assert!(
                        (got - e).abs() < 1e-4,
                        "level {lh}x{lw} ({i},{j}) ch {c}: {got} vs {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn decoder_scales_by_one_hundredth_and_splits_rotation_and_translation() {
    let device = Device::flex();
    let mut rng = Rng::new(5);
    let decoder = ScipadPoseDecoder::new(8, 6, 4, &device);
    let x = randn4(&mut rng, [3, 8, 2, 3], &device);
    let out = decoder.forward(x.clone());
    assert_eq!(out.axisangle.dims(), [3, 1, 3]);
    assert_eq!(out.translation.dims(), [3, 1, 3]);
    // By hand: relu(conv1x1) -> mean -> fc1 -> relu -> fc2 -> x0.01.
    let pooled: Tensor<2> = relu(decoder.squeeze.forward(x))
        .mean_dim(3)
        .mean_dim(2)
        .reshape([3, 6]);
    let hidden: Tensor<2> = relu(decoder.fc1.forward(pooled));
    let raw: Tensor<2> = decoder.fc2.forward(hidden).mul_scalar(0.01);
    let raw = values(raw);
    let (aa, tr) = (values(out.axisangle), values(out.translation));
    for b in 0..3 {
        assert!(close(&aa[3 * b..3 * b + 3], &raw[6 * b..6 * b + 3], 1e-6));
        assert!(close(
            &tr[3 * b..3 * b + 3],
            &raw[6 * b + 3..6 * b + 6],
            1e-6
        ));
    }
}
