//! Checks of back-projection, projection, intrinsics scaling and the pose matrices against
//! direct f64 evaluations of Monodepth2's formulas.
#![allow(deprecated)] // Device::ndarray is deprecated in favour of flex, but users asked for it.

use burn::prelude::*;
use burn::tensor::Distribution;
use scipad_geometry::camera::{
    intrinsics_matrix, inverse_intrinsics_matrix, scale_intrinsics, BackprojectDepth, Project3D,
};
use scipad_geometry::pose::{
    rot_from_axisangle, transformation_from_parameters, translation_matrix,
};

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn assert_close(a: &[f32], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (*x as f64 - y).abs() <= tol,
            "{what}: element {i}: {x} vs {y}"
        );
    }
}

const FX: f32 = 2.0;
const FY: f32 = 3.0;
const CX: f32 = 1.5;
const CY: f32 = 1.0;

#[test]
fn backprojection_is_depth_times_inverse_intrinsics_ray() {
    let device = Device::flex();
    let (h, w) = (3usize, 4usize);
    let depth = Tensor::<4>::random([2, 1, h, w], Distribution::Uniform(1.0, 5.0), &device);
    let depth_host = values(depth.clone());
    let inv_k = inverse_intrinsics_matrix(FX, FY, CX, CY, &device).repeat_dim(0, 2);
    let points = BackprojectDepth::new(h, w).forward(depth, inv_k).unwrap();
    assert_eq!(points.dims(), [2, 4, h * w]);

    let mut expected = vec![0.0f64; 2 * 4 * h * w];
    for b in 0..2 {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let d = depth_host[b * h * w + i] as f64;
                let base = b * 4 * h * w;
                expected[base + i] = d * (x as f64 - CX as f64) / FX as f64;
                expected[base + h * w + i] = d * (y as f64 - CY as f64) / FY as f64;
                expected[base + 2 * h * w + i] = d;
                expected[base + 3 * h * w + i] = 1.0;
            }
        }
    }
    assert_close(&values(points), &expected, 1e-5, "points");
}

#[test]
fn projection_of_backprojected_points_with_identity_pose_is_the_pixel_grid() {
    let device = Device::flex();
    let (h, w) = (3usize, 5usize);
    let depth = Tensor::<4>::random([1, 1, h, w], Distribution::Uniform(0.5, 20.0), &device);
    let k = intrinsics_matrix(FX, FY, CX, CY, &device);
    let inv_k = inverse_intrinsics_matrix(FX, FY, CX, CY, &device);
    let points = BackprojectDepth::new(h, w).forward(depth, inv_k).unwrap();
    let identity = Tensor::<2>::eye(4, &device).unsqueeze_dim::<3>(0);
    let pix = Project3D::new(h, w).forward(points, k, identity).unwrap();
    assert_eq!(pix.dims(), [1, h, w, 2]);

    let mut expected = Vec::new();
    for y in 0..h {
        for x in 0..w {
            expected.push((x as f64 / (w as f64 - 1.0) - 0.5) * 2.0);
            expected.push((y as f64 / (h as f64 - 1.0) - 0.5) * 2.0);
        }
    }
    assert_close(&values(pix), &expected, 1e-5, "normalised grid");
}

#[test]
fn projection_matches_hand_computed_values() {
    let device = Device::flex();
    // Two points in a 1x2 "image": (1, 2, 4) and (−1, 0, 2).
    let points = Tensor::<3>::from_data(
        TensorData::new(vec![1.0f32, -1.0, 2.0, 0.0, 4.0, 2.0, 1.0, 1.0], [1, 4, 2]),
        &device,
    );
    let k = intrinsics_matrix(FX, FY, CX, CY, &device);
    // T translates by (0.5, 0, 0).
    let t = translation_matrix(Tensor::<2>::from_data([[0.5f32, 0.0, 0.0]], &device));
    let (h, w) = (1usize, 2usize);
    let pix = Project3D::new(h, w).forward(points, k, t).unwrap();
    let eps = 1e-7f64;
    let u = |x: f64, z: f64| FX as f64 * x / (z + eps) + CX as f64 * z / (z + eps);
    // Height 1 has no extent: its normalised y is (0 − 0.5)·2 = −1 by our rule.
    let expected = vec![
        (u(1.5, 4.0) / (w as f64 - 1.0) - 0.5) * 2.0,
        -1.0,
        (u(-0.5, 2.0) / (w as f64 - 1.0) - 0.5) * 2.0,
        -1.0,
    ];
    assert_close(&values(pix), &expected, 1e-5, "hand values");
}

#[test]
fn shape_errors_name_the_argument() {
    let device = Device::flex();
    let depth = Tensor::<4>::ones([1, 1, 3, 4], &device);
    let inv_k = inverse_intrinsics_matrix(FX, FY, CX, CY, &device);
    let err = BackprojectDepth::new(4, 4)
        .forward(depth.clone(), inv_k.clone())
        .unwrap_err();
    assert_eq!(err.what, "BackprojectDepth depth");
    assert!(err.to_string().contains("[B, 1, 4, 4]"), "{err}");
    let err = BackprojectDepth::new(3, 4)
        .forward(depth, inv_k.repeat_dim(0, 2))
        .unwrap_err();
    assert_eq!(err.what, "BackprojectDepth inv_k");
    let points = Tensor::<3>::ones([1, 4, 12], &device);
    let err = Project3D::new(3, 4)
        .forward(
            points,
            Tensor::ones([1, 3, 3], &device),
            Tensor::ones([1, 4, 4], &device),
        )
        .unwrap_err();
    assert_eq!(err.what, "Project3D k");
}

#[test]
fn scaled_intrinsics_halve_focal_lengths_and_principal_point_per_scale() {
    let device = Device::flex();
    let k = intrinsics_matrix(100.0, 80.0, 64.0, 32.0, &device);
    for scale in 0..4u32 {
        let f = 0.5f64.powi(scale as i32);
        #[rustfmt::skip]
        let expected = vec![
            100.0 * f, 0.0, 64.0 * f, 0.0,
            0.0, 80.0 * f, 32.0 * f, 0.0,
            0.0, 0.0, 1.0, 0.0,
            0.0, 0.0, 0.0, 1.0,
        ];
        assert_close(
            &values(scale_intrinsics(k.clone(), scale)),
            &expected,
            1e-5,
            "K",
        );
    }
}

/// Rodrigues' formula in f64, as Monodepth2 writes it (with its 1e-7 on the angle).
fn rodrigues(v: [f64; 3]) -> [[f64; 3]; 3] {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let a = v.map(|c| c / (angle + 1e-7));
    let (ca, sa) = (angle.cos(), angle.sin());
    let c = 1.0 - ca;
    let (x, y, z) = (a[0], a[1], a[2]);
    [
        [x * x * c + ca, x * y * c - z * sa, z * x * c + y * sa],
        [x * y * c + z * sa, y * y * c + ca, y * z * c - x * sa],
        [z * x * c - y * sa, y * z * c + x * sa, z * z * c + ca],
    ]
}

#[test]
fn rotation_matches_rodrigues_in_f64() {
    let device = Device::flex();
    let vecs: Vec<[f64; 3]> = vec![
        [0.1, -0.2, 0.3],
        [1.0, 0.5, -2.0],
        [0.0, 0.0, 0.0],
        [0.0, 0.0, std::f64::consts::FRAC_PI_2],
    ];
    let flat: Vec<f32> = vecs.iter().flatten().map(|v| *v as f32).collect();
    let rot = rot_from_axisangle(Tensor::<2>::from_data(
        TensorData::new(flat, [4, 3]),
        &device,
    ));
    assert_eq!(rot.dims(), [4, 4, 4]);
    let mut expected = Vec::new();
    for v in &vecs {
        let r = rodrigues(*v);
        for row in 0..4 {
            for col in 0..4 {
                expected.push(if row < 3 && col < 3 {
                    r[row][col]
                } else if row == col {
                    1.0
                } else {
                    0.0
                });
            }
        }
    }
    assert_close(&values(rot.clone()), &expected, 1e-5, "rotation");
    // A quarter turn about z sends x to y.
    let r = values(rot.slice([3..4, 0..3, 0..3]));
    assert_close(
        &r,
        &[0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        1e-5,
        "quarter turn",
    );
}

#[test]
fn inverted_transform_is_the_inverse() {
    let device = Device::flex();
    let axisangle = Tensor::<2>::random([3, 3], Distribution::Uniform(-0.5, 0.5), &device);
    let translation = Tensor::<2>::random([3, 3], Distribution::Uniform(-2.0, 2.0), &device);
    let m = transformation_from_parameters(axisangle.clone(), translation.clone(), false);
    let m_inv = transformation_from_parameters(axisangle.clone(), translation.clone(), true);
    let product = values(m_inv.matmul(m.clone()));
    let identity: Vec<f64> = (0..3)
        .flat_map(|_| (0..16).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }))
        .collect();
    assert_close(&product, &identity, 1e-5, "M⁻¹·M");
    // Not inverted, the translation is the last column as is (T · R).
    let last_col = values(m.slice([0..3, 0..3, 3..4]));
    let t: Vec<f64> = values(translation).into_iter().map(f64::from).collect();
    assert_close(&last_col, &t, 1e-6, "translation column");
}

/// The transform's gradient with respect to the pose parameters, against central differences
/// of `sum(M · W)`, on flex and ndarray.
fn check_pose_gradient(device: Device) {
    let ad = device.clone().autodiff();
    let params = [0.3f32, -0.2, 0.1, 0.5, -1.0, 2.0];
    let weights: Vec<f32> = (0..16).map(|i| ((i * 7) % 5) as f32 - 2.0).collect();
    let objective = |p: [f32; 6], invert: bool| -> f64 {
        let a = Tensor::<2>::from_data(TensorData::new(p[..3].to_vec(), [1, 3]), &device);
        let t = Tensor::<2>::from_data(TensorData::new(p[3..].to_vec(), [1, 3]), &device);
        let w = Tensor::<3>::from_data(TensorData::new(weights.clone(), [1, 4, 4]), &device);
        let s: f32 = (transformation_from_parameters(a, t, invert) * w)
            .sum()
            .into_scalar();
        s as f64
    };
    for invert in [false, true] {
        let a = Tensor::<2>::from_data(TensorData::new(params[..3].to_vec(), [1, 3]), &ad)
            .require_grad();
        let t = Tensor::<2>::from_data(TensorData::new(params[3..].to_vec(), [1, 3]), &ad)
            .require_grad();
        let w = Tensor::<3>::from_data(TensorData::new(weights.clone(), [1, 4, 4]), &ad);
        let loss = (transformation_from_parameters(a.clone(), t.clone(), invert) * w).sum();
        let grads = loss.backward();
        let mut analytic = values(a.grad(&grads).expect("gradient to the axis-angle"));
        analytic.extend(values(t.grad(&grads).expect("gradient to the translation")));
        let eps = 1e-3f32;
        for i in 0..6 {
            let (mut plus, mut minus) = (params, params);
            plus[i] += eps;
            minus[i] -= eps;
            let numeric = (objective(plus, invert) - objective(minus, invert)) / (2.0 * eps as f64);
            assert!(
                (numeric - analytic[i] as f64).abs() < 1e-2 * (1.0 + numeric.abs()),
                "invert {invert}, parameter {i}: {numeric} vs {}",
                analytic[i]
            );
        }
    }
}

#[test]
fn pose_gradient_matches_finite_differences_on_flex() {
    check_pose_gradient(Device::flex());
}

#[test]
fn pose_gradient_matches_finite_differences_on_ndarray() {
    check_pose_gradient(Device::ndarray());
}

/// `small_matmul` (the element-wise product sum the geometry uses instead of a GPU matmul)
/// equals `matmul`, with the batch dimension broadcast from either side.
#[test]
fn small_matmul_equals_matmul_and_broadcasts_the_batch() {
    use scipad_geometry::camera::small_matmul;
    let device = Device::flex();
    let a = Tensor::<3>::random([3, 3, 4], Distribution::Uniform(-2.0, 2.0), &device);
    let b = Tensor::<3>::random([1, 4, 5], Distribution::Uniform(-2.0, 2.0), &device);
    let expected = values(a.clone().matmul(b.clone().repeat_dim(0, 3)));
    let got = small_matmul(a.clone(), b.clone());
    assert_eq!(got.dims(), [3, 3, 5]);
    let expected64: Vec<f64> = expected.iter().map(|&v| v as f64).collect();
    assert_close(&values(got), &expected64, 1e-5, "a · b");
    let got = small_matmul(b.clone().swap_dims(1, 2), a.clone().swap_dims(1, 2)); // [1,5,4]·[3,4,3]
    let expected = values(b.swap_dims(1, 2).repeat_dim(0, 3).matmul(a.swap_dims(1, 2)));
    let expected64: Vec<f64> = expected.iter().map(|&v| v as f64).collect();
    assert_close(&values(got), &expected64, 1e-5, "broadcast lhs");
}

/// No rotation (a zero axis-angle, where the angle's square root has an infinite
/// derivative) still gives finite gradients, as torch.norm does in Monodepth2.
#[test]
fn a_zero_rotation_has_finite_gradients() {
    let ad = Device::flex().autodiff();
    let a = Tensor::<2>::zeros([2, 3], &ad).require_grad();
    let t = Tensor::<2>::ones([2, 3], &ad).require_grad();
    let w = Tensor::<3>::random([2, 4, 4], Distribution::Default, &ad);
    let loss = (transformation_from_parameters(a.clone(), t, false) * w).sum();
    let grads = loss.backward();
    let g = values(a.grad(&grads).expect("gradient to the axis-angle"));
    assert!(g.iter().all(|v| v.is_finite()), "axis-angle gradient {g:?}");
}
