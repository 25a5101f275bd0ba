//! CAFFE (paper eq. 1-5) against a direct element-by-element evaluation, and its behaviour on
//! inputs whose answer is known: shifted copies, flat and occluded windows, sub-pixel shifts.

mod pose_scipad_common;

use burn::tensor::{Device, Tensor};
use pose_scipad_common::{randn4, tensor4, values, Rng};
use scipad_model::pose_scipad::caffe::{caffe, caffe_with, window_affinity, CaffeOptions};
use scipad_model::pose_scipad::ScipadPoseError;

/// Eq. 1-5 written out pixel by pixel, in f64, with no tensor operation at all.
/// Returns (flow `[B,2,H,W]` as (dy, dx), confidence `[B,1,H,W]`).
fn direct_caffe(
    target: &[f32],
    reference: &[f32],
    [b, c, h, w]: [usize; 4],
    window: usize,
    tau: f64,
    normalize: bool,
) -> (Vec<f64>, Vec<f64>) {
    let at = |v: &[f32], bi: usize, ci: usize, y: usize, x: usize| {
        v[((bi * c + ci) * h + y) * w + x] as f64
    };
    let norm = |v: &[f32], bi: usize, y: usize, x: usize| {
        if !normalize {
            return 1.0;
        }
        let s: f64 = (0..c).map(|ci| at(v, bi, ci, y, x).powi(2)).sum();
        s.sqrt().max(1e-12)
    };
    let r = (window / 2) as isize;
    let mut flow = vec![0.0; b * 2 * h * w];
    let mut conf = vec![0.0; b * h * w];
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                let nt = norm(target, bi, y, x);
                // Eq. 2: affinity with every window position, 0 outside the image.
                let mut affinity = Vec::new();
                let mut offsets = Vec::new();
                for oy in -r..=r {
                    for ox in -r..=r {
                        let (ry, rx) = (y as isize + oy, x as isize + ox);
                        let a = if ry < 0 || rx < 0 || ry >= h as isize || rx >= w as isize {
                            0.0
                        } else {
                            let (ry, rx) = (ry as usize, rx as usize);
                            let nr = norm(reference, bi, ry, rx);
                            (0..c)
                                .map(|ci| {
                                    at(target, bi, ci, y, x) / nt * at(reference, bi, ci, ry, rx)
                                        / nr
                                })
                                .sum()
                        };
                        affinity.push(a);
                        offsets.push((oy as f64, ox as f64));
                    }
                }
                // Eq. 4: softmax and 2D soft-argmax.
                let z: f64 = affinity.iter().map(|a| (a / tau).exp()).sum();
                let prob: Vec<f64> = affinity.iter().map(|a| (a / tau).exp() / z).collect();
                let dy: f64 = prob.iter().zip(&offsets).map(|(p, o)| p * o.0).sum();
                let dx: f64 = prob.iter().zip(&offsets).map(|(p, o)| p * o.1).sum();
                // Eq. 5: max affinity x max probability.
                let max_a = affinity.iter().cloned().fold(f64::MIN, f64::max);
                let max_p = prob.iter().cloned().fold(f64::MIN, f64::max);
                flow[((bi * 2) * h + y) * w + x] = dy;
                flow[((bi * 2 + 1) * h + y) * w + x] = dx;
                conf[(bi * h + y) * w + x] = max_a * max_p;
            }
        }
    }
    (flow, conf)
}

fn max_abs_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - y).abs())
        .fold(0.0, f64::max)
}

fn check_against_direct(device: &Device) {
    let mut rng = Rng::new(7);
    let shape = [2, 6, 5, 7];
    for (window, tau, normalize) in [
        (3, 1.0, true),
        (5, 1.0, true),
        (9, 1.0, true),
        (5, 0.3, true),
        (3, 1.0, false),
        (5, 2.0, false),
    ] {
        let t = rng.normals(shape.iter().product());
        // Unnormalised features at another scale, so that normalisation matters.
        let rf: Vec<f32> = rng
            .normals(shape.iter().product())
            .iter()
            .map(|v| 0.4 * v)
            .collect();
        let out = caffe_with(
            tensor4(t.clone(), shape, device),
            tensor4(rf.clone(), shape, device),
            window,
            &CaffeOptions {
                temperature: tau,
                normalize,
            },
        )
        .expect("valid CAFFE input");
        assert_eq!(out.flow.dims(), [2, 2, 5, 7]);
        assert_eq!(out.confidence.dims(), [2, 1, 5, 7]);
        let (flow, conf) = direct_caffe(&t, &rf, shape, window, tau, normalize);
        let tol = if normalize { 1e-5 } else { 1e-4 };
        let df = max_abs_diff(&values(out.flow), &flow);
        let dc = max_abs_diff(&values(out.confidence), &conf);
        assert!(
            df < tol && dc < tol,
            "window {window}, tau {tau}, normalize {normalize}: flow diff {df}, confidence diff {dc}"
        );
    }
}

#[test]
fn caffe_equals_direct_evaluation_on_flex() {
    check_against_direct(&Device::flex());
}

#[test]
fn caffe_equals_direct_evaluation_on_ndarray() {
    #[allow(deprecated)] // ndarray is deprecated upstream but still a supported backend here
    check_against_direct(&Device::ndarray());
}

/// Textured features that are smooth functions of the position: channel pairs
/// `(cos(w . (p - s) + phi), sin(w . (p - s) + phi))` with random 2D frequencies `w` of
/// standard deviation `sigma` (radians per pixel). The reference built with shift `s` is the
/// target moved by `s`: `reference(p) = target(p - s)`, so the true flow is `s` everywhere.
/// The cosine similarity of two positions is `mean(cos(w . delta))`, an even, smooth function
/// of their offset `delta`: the soft-argmax of a correct CAFFE is centred on the true shift.
fn waves(
    freqs: &[(f32, f32, f32)],
    h: usize,
    w: usize,
    shift: (f32, f32),
    device: &Device,
) -> Tensor<4> {
    let c = 2 * freqs.len();
    let mut v = vec![0.0f32; c * h * w];
    for (k, (wy, wx, phi)) in freqs.iter().enumerate() {
        for y in 0..h {
            for x in 0..w {
                let arg = wy * (y as f32 - shift.0) + wx * (x as f32 - shift.1) + phi;
                v[((2 * k) * h + y) * w + x] = arg.cos();
                v[((2 * k + 1) * h + y) * w + x] = arg.sin();
            }
        }
    }
    tensor4(v, [1, c, h, w], device)
}

fn random_freqs(rng: &mut Rng, n: usize, sigma: f32) -> Vec<(f32, f32, f32)> {
    (0..n)
        .map(|_| {
            (
                sigma * rng.normal(),
                sigma * rng.normal(),
                2.0 * std::f32::consts::PI * rng.uniform(),
            )
        })
        .collect()
}

/// Mean flow (dy, dx) over the pixels whose whole window lies inside the image.
fn interior_mean_flow(flow: Tensor<4>, r: usize) -> (f32, f32) {
    let [_, _, h, w] = flow.dims();
    let v = values(flow);
    let (mut sy, mut sx, mut n) = (0.0, 0.0, 0.0);
    for y in r..h - r {
        for x in r..w - r {
            sy += v[y * w + x];
            sx += v[(h + y) * w + x];
            n += 1.0;
        }
    }
    (sy / n, sx / n)
}

#[test]
fn flow_has_the_sign_of_the_shift_and_grows_with_it() {
    let device = Device::flex();
    let mut rng = Rng::new(11);
    let freqs = random_freqs(&mut rng, 48, 0.5);
    let (h, w, window) = (14, 14, 5);
    let target = waves(&freqs, h, w, (0.0, 0.0), &device);
    let shifts = [-2.0f32, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0];
    // Horizontal shifts move dx, vertical shifts move dy, with the paper's tau = 1.
    for axis in 0..2 {
        let mut previous = f32::NEG_INFINITY;
        for &s in &shifts {
            let shift = if axis == 0 { (s, 0.0) } else { (0.0, s) };
            let reference = waves(&freqs, h, w, shift, &device);
            let out = caffe(target.clone(), reference, window).unwrap();
            let (dy, dx) = interior_mean_flow(out.flow, window / 2);
            let (along, across) = if axis == 0 { (dy, dx) } else { (dx, dy) };
            assert!(
                along > previous,
                "axis {axis}: flow {along} at shift {s} not above {previous}"
            );
            if s != 0.0 {
                assert_eq!(
                    along.signum(),
                    s.signum(),
                    "axis {axis}: flow {along} for shift {s}"
                );
            } else {
                assert!(along.abs() < 1e-3, "axis {axis}: flow {along} for no shift");
            }
            assert!(
                // Random frequencies are not exactly isotropic: allow some cross talk.
                across.abs() <= 0.5 * along.abs() + 1e-3,
                "axis {axis}: cross flow {across} at shift {s}"
            );
            previous = along;
        }
    }
}

#[test]
fn confidence_is_higher_for_a_unique_match_than_for_flat_or_occluded_windows() {
    let device = Device::flex();
    let mut rng = Rng::new(5);
    let (c, h, w, window) = (64, 9, 9, 5);
    let (y, x) = (4, 4); // a pixel whose 5x5 window lies inside the image
    let conf_at = |target: Tensor<4>, reference: Tensor<4>| -> f32 {
        values(caffe(target, reference, window).unwrap().confidence)[y * w + x]
    };

    // Unique match: the reference is the target moved by (1, -1) (random features, so every
    // other window position is nearly orthogonal).
    let field = randn4(&mut rng, [1, c, h + 2, w + 2], &device);
    let target = field.clone().slice([0..1, 0..c, 1..1 + h, 1..1 + w]);
    let moved = field.slice([0..1, 0..c, 0..h, 2..2 + w]); // moved[y,x] = target[y-1, x+1]
    let unique = conf_at(target.clone(), moved);

    // Flat window: the same feature vector everywhere, every affinity is 1.
    let v = rng.normals(c);
    let flat_values: Vec<f32> = (0..c)
        .flat_map(|ci| std::iter::repeat_n(v[ci], h * w))
        .collect();
    let flat_t = tensor4(flat_values, [1, c, h, w], &device);
    let flat = conf_at(flat_t.clone(), flat_t);

    // Occluded: something else entirely covers the window in the reference.
    let occluder = randn4(&mut rng, [1, c, h, w], &device);
    let occluded = conf_at(target, occluder);

    // Flat: max affinity 1 x uniform probability 1/25.
    assert!((flat - 1.0 / 25.0).abs() < 1e-5, "flat confidence {flat}");
    assert!(unique > flat, "unique {unique} <= flat {flat}");
    assert!(unique > occluded, "unique {unique} <= occluded {occluded}");
    // With tau = 1 a perfect unique match still cannot reach 1 (see the module docs).
    assert!(unique < 0.2, "unique {unique}");
}

#[test]
fn small_temperature_recovers_sub_pixel_shifts() {
    let device = Device::flex();
    let mut rng = Rng::new(3);
    let freqs = random_freqs(&mut rng, 64, 0.5);
    let (h, w, window) = (16, 16, 9);
    let r = window / 2;
    let target = waves(&freqs, h, w, (0.0, 0.0), &device);
    let options = CaffeOptions {
        temperature: 0.1,
        normalize: true,
    };
    for shift in [(0.3f32, -0.6f32), (-1.25, 0.75), (0.0, 1.6), (2.4, -1.1)] {
        let reference = waves(&freqs, h, w, shift, &device);
        let out = caffe_with(target.clone(), reference, window, &options).unwrap();
        let v = values(out.flow);
        // Every pixel whose window lies inside the image, not only on average.
        for y in r..h - r {
            for x in r..w - r {
                let (dy, dx) = (v[y * w + x], v[(h + y) * w + x]);
                assert!(
                    (dy - shift.0).abs() < 0.1 && (dx - shift.1).abs() < 0.1,
                    "shift {shift:?}: flow ({dy}, {dx}) at ({y}, {x})"
                );
            }
        }
    }
}

#[test]
fn caffe_gradients_match_finite_differences() {
    // CAFFE carries gradients when the flow backbone is unfrozen (Table V ablation).
    let device = Device::flex().autodiff();
    let mut rng = Rng::new(21);
    let shape = [1, 4, 4, 5];
    let n: usize = shape.iter().product();
    let t0 = rng.normals(n);
    let r0 = rng.normals(n);
    let wf = tensor4(rng.normals(2 * 20), [1, 2, 4, 5], &device);
    let wc = tensor4(rng.normals(20), [1, 1, 4, 5], &device);
    let loss = |t: Tensor<4>, r: Tensor<4>| -> Tensor<1> {
        let out = caffe(t, r, 3).unwrap();
        (out.flow * wf.clone()).sum() + (out.confidence * wc.clone()).sum()
    };
    let t = tensor4(t0.clone(), shape, &device).require_grad();
    let r = tensor4(r0.clone(), shape, &device).require_grad();
    let grads = loss(t.clone(), r.clone()).backward();
    let gt = values(t.grad(&grads).unwrap());
    let gr = values(r.grad(&grads).unwrap());
    let eval = |tv: &[f32], rv: &[f32]| -> f64 {
        values(loss(
            tensor4(tv.to_vec(), shape, &device),
            tensor4(rv.to_vec(), shape, &device),
        ))[0] as f64
    };
    let eps = 1e-2f32;
    for i in (0..n).step_by(7) {
        for (which, grad) in [(0, &gt), (1, &gr)] {
            let (mut tp, mut tm, mut rp, mut rm) = (t0.clone(), t0.clone(), r0.clone(), r0.clone());
            if which == 0 {
                tp[i] += eps;
                tm[i] -= eps;
            } else {
                rp[i] += eps;
                rm[i] -= eps;
            }
            let fd = (eval(&tp, &rp) - eval(&tm, &rm)) / (2.0 * eps as f64);
            let g = grad[i] as f64;
            assert!(
                (fd - g).abs() < 2e-2 * (1.0 + fd.abs()),
                "{} element {i}: autodiff {g}, finite difference {fd}",
                if which == 0 { "target" } else { "reference" }
            );
        }
    }
}

#[test]
fn bad_inputs_are_rejected_with_named_errors() {
    let device = Device::flex();
    let a = Tensor::<4>::zeros([1, 3, 4, 4], &device);
    let b = Tensor::<4>::zeros([1, 3, 4, 5], &device);
    assert!(matches!(
        caffe(a.clone(), a.clone(), 4),
        Err(ScipadPoseError::BadWindow { window: 4 })
    ));
    assert!(matches!(
        caffe(a.clone(), a.clone(), 0),
        Err(ScipadPoseError::BadWindow { window: 0 })
    ));
    let err = window_affinity(a.clone(), b, 3).unwrap_err();
    assert!(err.to_string().contains("reference"), "{err}");
    let bad_tau = CaffeOptions {
        temperature: 0.0,
        normalize: true,
    };
    assert!(matches!(
        caffe_with(a.clone(), a, 3, &bad_tau),
        Err(ScipadPoseError::BadTemperature { .. })
    ));
}

/// The affinity volume itself (eq. 2) against dot products written out, in window order
/// `ky * d + kx`, with zeros outside the image: windows wider than the map, the 1x1 window,
/// and wider maps (widths 24, 32 and 40).
#[test]
fn window_affinity_equals_direct_dot_products() {
    let device = Device::flex();
    let mut rng = Rng::new(11);
    for (shape, windows) in [
        ([2, 3, 4, 6], &[1, 3, 7, 9][..]),
        ([1, 2, 3, 32], &[3, 5, 9][..]),
        ([1, 2, 2, 24], &[9][..]),
        ([2, 1, 2, 40], &[3, 11][..]),
    ] {
        let [b, c, h, w] = shape;
        let t = rng.normals(b * c * h * w);
        let rf = rng.normals(b * c * h * w);
        let at = |v: &[f32], bi: usize, ci: usize, y: usize, x: usize| {
            v[((bi * c + ci) * h + y) * w + x] as f64
        };
        for &window in windows {
            let got = values(
                window_affinity(
                    tensor4(t.clone(), shape, &device),
                    tensor4(rf.clone(), shape, &device),
                    window,
                )
                .expect("valid window"),
            );
            let n = window * window;
            assert_eq!(got.len(), b * n * h * w);
            let r = (window / 2) as isize;
            let mut worst = 0f64;
            for bi in 0..b {
                for k in 0..n {
                    let (oy, ox) = ((k / window) as isize - r, (k % window) as isize - r);
                    for y in 0..h {
                        for x in 0..w {
                            let (ry, rx) = (y as isize + oy, x as isize + ox);
                            let outside = ry < 0 || rx < 0 || ry >= h as isize || rx >= w as isize;
                            let want: f64 = if outside {
                                0.0
                            } else {
                                (0..c)
                                    .map(|ci| {
                                        at(&t, bi, ci, y, x)
                                            * at(&rf, bi, ci, ry as usize, rx as usize)
                                    })
                                    .sum()
                            };
                            let v = got[((bi * n + k) * h + y) * w + x] as f64;
                            worst = worst.max((v - want).abs());
                        }
                    }
                }
            }
            assert!(
                worst < 1e-5,
                "{shape:?}, window {window}: max error {worst}"
            );
        }
    }
}

/// A pixel whose feature vector is all zero (common after a ReLU) gets a finite gradient
/// from the channel normalisation, as from torch's `F.normalize` (unfrozen flow backbone).
#[test]
fn normalising_an_all_zero_feature_vector_has_finite_gradients() {
    use scipad_model::pose_scipad::caffe::l2_normalize_channels;
    let device = Device::flex().autodiff();
    let mut rng = Rng::new(5);
    let mut x = rng.normals(4 * 6);
    for c in 0..4 {
        x[c * 6 + 2] = 0.0; // pixel 2: every channel zero
    }
    let x = tensor4(x, [1, 4, 2, 3], &device).require_grad();
    let w = tensor4(rng.normals(4 * 6), [1, 4, 2, 3], &device);
    let loss = (l2_normalize_channels(x.clone()) * w).sum();
    let grads = loss.backward();
    let g = values(x.grad(&grads).expect("gradient to the features"));
    assert!(g.iter().all(|v| v.is_finite()), "feature gradient {g:?}");
}
