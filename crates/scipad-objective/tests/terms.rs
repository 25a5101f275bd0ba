//! The loss terms one by one, against direct f64 evaluations of Monodepth2's formulas.

use burn::prelude::*;
use burn::tensor::Distribution;
use scipad_objective::photometric::{
    min_reprojection, reprojection_error, MinReprojectionOptions, PhotometricWeights,
};
use scipad_objective::smoothness::{edge_aware_smoothness, mean_normalise};
use scipad_objective::ssim::{ssim_loss, SSIM_C1, SSIM_C2};
use scipad_objective::ObjectiveError;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// A `[B, C, H, W]` image as f64, row-major.
struct Image {
    dims: [usize; 4],
    data: Vec<f64>,
}

impl Image {
    fn of(t: &Tensor<4>) -> Self {
        Self {
            dims: t.dims(),
            data: values(t.clone()).into_iter().map(f64::from).collect(),
        }
    }
    /// Value with reflection padding (PyTorch's `ReflectionPad2d`: mirror without the edge).
    fn reflect(&self, b: usize, c: usize, y: isize, x: isize) -> f64 {
        let [_, ch, h, w] = self.dims;
        let r = |i: isize, n: usize| -> usize {
            let n = n as isize;
            let i = if i < 0 { -i } else { i };
            (if i >= n { 2 * (n - 1) - i } else { i }) as usize
        };
        self.data[((b * ch + c) * h + r(y, h)) * w + r(x, w)]
    }
}

/// Monodepth2's SSIM loss at one pixel, in f64.
fn ssim_f64(x: &Image, y: &Image, b: usize, c: usize, py: usize, px: usize) -> f64 {
    let mut s = [0.0f64; 5]; // Σx, Σy, Σx², Σy², Σxy
    for dy in -1..=1isize {
        for dx in -1..=1isize {
            let a = x.reflect(b, c, py as isize + dy, px as isize + dx);
            let v = y.reflect(b, c, py as isize + dy, px as isize + dx);
            s[0] += a;
            s[1] += v;
            s[2] += a * a;
            s[3] += v * v;
            s[4] += a * v;
        }
    }
    let [mx, my, mxx, myy, mxy] = s.map(|v| v / 9.0);
    let (sx, sy, sxy) = (mxx - mx * mx, myy - my * my, mxy - mx * my);
    let n = (2.0 * mx * my + SSIM_C1) * (2.0 * sxy + SSIM_C2);
    let d = (mx * mx + my * my + SSIM_C1) * (sx + sy + SSIM_C2);
    ((1.0 - n / d) / 2.0).clamp(0.0, 1.0)
}

fn random_pair(dims: [usize; 4]) -> (Tensor<4>, Tensor<4>) {
    let device = Device::flex();
    let x = Tensor::<4>::random(dims, Distribution::Default, &device);
    // y correlated with x, so SSIM is neither 0 nor 1.
    let y = (x.clone().mul_scalar(0.7)
        + Tensor::<4>::random(dims, Distribution::Default, &device).mul_scalar(0.3))
    .clamp(0.0, 1.0);
    (x, y)
}

#[test]
fn ssim_of_an_image_with_itself_is_zero() {
    let (x, _) = random_pair([2, 3, 6, 7]);
    let loss = values(ssim_loss(x.clone(), x).unwrap());
    let max = loss.iter().cloned().fold(0.0f32, f32::max);
    assert!(max < 1e-5, "SSIM loss of identical images reached {max}");
}

#[test]
fn ssim_matches_direct_f64_evaluation() {
    let dims = [2, 3, 5, 6];
    let (x, y) = random_pair(dims);
    let got = values(ssim_loss(x.clone(), y.clone()).unwrap());
    let (xi, yi) = (Image::of(&x), Image::of(&y));
    let mut i = 0;
    let mut max_expected = 0.0f64;
    for b in 0..dims[0] {
        for c in 0..dims[1] {
            for py in 0..dims[2] {
                for px in 0..dims[3] {
                    let e = ssim_f64(&xi, &yi, b, c, py, px);
                    max_expected = max_expected.max(e);
                    assert!(
                        (got[i] as f64 - e).abs() < 1e-4,
                        "pixel ({b},{c},{py},{px}): {} vs {e}",
                        got[i]
                    );
                    i += 1;
                }
            }
        }
    }
    assert!(max_expected > 0.05, "test images too similar to be a check");
}

#[test]
fn reprojection_error_is_weighted_ssim_plus_l1_averaged_over_channels() {
    let dims = [1, 3, 4, 5];
    let (pred, target) = random_pair(dims);
    let weights = PhotometricWeights::default();
    assert_eq!((weights.ssim, weights.l1), (0.85, 0.15));
    let got = values(reprojection_error(pred.clone(), target.clone(), weights).unwrap());
    let (p, t) = (Image::of(&pred), Image::of(&target));
    for py in 0..dims[2] {
        for px in 0..dims[3] {
            let mut ssim = 0.0;
            let mut l1 = 0.0;
            for c in 0..3 {
                ssim += ssim_f64(&p, &t, 0, c, py, px) / 3.0;
                l1 += (t.data[(c * 4 + py) * 5 + px] - p.data[(c * 4 + py) * 5 + px]).abs() / 3.0;
            }
            let e = 0.85 * ssim + 0.15 * l1;
            let g = got[py * 5 + px] as f64;
            assert!((g - e).abs() < 1e-4, "pixel ({py},{px}): {g} vs {e}");
        }
    }
    // Without SSIM it is the plain weighted L1.
    let l1_only = PhotometricWeights { ssim: 0.0, l1: 1.0 };
    let got = values(reprojection_error(pred.clone(), target.clone(), l1_only).unwrap());
    let l1: Vec<f32> = values((target - pred).abs().mean_dim(1));
    assert_eq!(got, l1);
}

#[test]
fn smoothness_matches_direct_f64_evaluation() {
    let device = Device::flex();
    let disp = Tensor::<4>::random([2, 1, 4, 5], Distribution::Uniform(0.1, 1.0), &device);
    let image = Tensor::<4>::random([2, 3, 4, 5], Distribution::Default, &device);
    let got: f32 = edge_aware_smoothness(mean_normalise(disp.clone()), image.clone())
        .unwrap()
        .into_scalar();

    let (d, im) = (Image::of(&disp), Image::of(&image));
    let (h, w) = (4usize, 5usize);
    let (mut sx, mut sy) = (0.0f64, 0.0f64);
    for b in 0..2 {
        let mean: f64 = d.data[b * h * w..(b + 1) * h * w].iter().sum::<f64>() / (h * w) as f64;
        let nd = |y: usize, x: usize| d.data[(b * h + y) * w + x] / (mean + 1e-7);
        let px = |c: usize, y: usize, x: usize| im.data[((b * 3 + c) * h + y) * w + x];
        for y in 0..h {
            for x in 0..w {
                if x + 1 < w {
                    let gi: f64 = (0..3)
                        .map(|c| (px(c, y, x) - px(c, y, x + 1)).abs())
                        .sum::<f64>()
                        / 3.0;
                    sx += (nd(y, x) - nd(y, x + 1)).abs() * (-gi).exp();
                }
                if y + 1 < h {
                    let gi: f64 = (0..3)
                        .map(|c| (px(c, y, x) - px(c, y + 1, x)).abs())
                        .sum::<f64>()
                        / 3.0;
                    sy += (nd(y, x) - nd(y + 1, x)).abs() * (-gi).exp();
                }
            }
        }
    }
    let expected = sx / (2 * h * (w - 1)) as f64 + sy / (2 * (h - 1) * w) as f64;
    assert!(
        ((got as f64) - expected).abs() < 1e-5,
        "{got} vs {expected}"
    );

    // Smoothness is invariant to the disparity's overall scale, thanks to the normalisation.
    let scaled: f32 = edge_aware_smoothness(mean_normalise(disp.mul_scalar(3.0)), image)
        .unwrap()
        .into_scalar();
    assert!((scaled - got).abs() < 1e-5);
}

/// Where the warped error is larger than the identity error, auto-masking picks the identity
/// (the pixel is masked); elsewhere the warped error; and the result is their minimum.
#[test]
fn automask_picks_identity_where_warping_is_worse() {
    let device = Device::flex();
    let (h, w) = (3usize, 4usize);
    // Two sources. Warped errors: 0.2 on the left half, 0.8 on the right half.
    let halves = |left: f32, right: f32| {
        let data: Vec<f32> = (0..h * w)
            .map(|i| if i % w < w / 2 { left } else { right })
            .collect();
        Tensor::<4>::from_data(TensorData::new(data, [1, 1, h, w]), &device)
    };
    let warped = vec![halves(0.2, 0.8), halves(0.3, 0.9)];
    // Identity errors: 0.5 everywhere for one source, 0.6 for the other.
    let identity = vec![halves(0.5, 0.5), halves(0.6, 0.6)];
    let out = min_reprojection(
        warped.clone(),
        identity.clone(),
        MinReprojectionOptions::default(),
    )
    .unwrap();
    let error = values(out.error);
    let selected = values(out.identity_selected);
    for i in 0..h * w {
        let left = i % w < w / 2;
        assert_eq!(selected[i], if left { 0.0 } else { 1.0 }, "pixel {i}");
        let expected = if left { 0.2 } else { 0.5 };
        assert!(
            (error[i] - expected).abs() < 1e-4,
            "pixel {i}: {}",
            error[i]
        );
    }

    // Without auto-masking: the minimum over the warped errors only, nothing masked.
    let options = MinReprojectionOptions {
        automask: false,
        ..Default::default()
    };
    let out = min_reprojection(warped.clone(), vec![], options).unwrap();
    let error = values(out.error);
    assert!(values(out.identity_selected).iter().all(|v| *v == 0.0));
    for i in 0..h * w {
        let expected = if i % w < w / 2 { 0.2 } else { 0.8 };
        assert!((error[i] - expected).abs() < 1e-6);
    }

    // Averaging over sources first (Monodepth2's --avg_reprojection).
    let options = MinReprojectionOptions {
        average_sources: true,
        ..Default::default()
    };
    let error = values(min_reprojection(warped, identity, options).unwrap().error);
    for i in 0..h * w {
        let expected = if i % w < w / 2 { 0.25 } else { 0.55 };
        assert!(
            (error[i] - expected).abs() < 1e-4,
            "pixel {i}: {}",
            error[i]
        );
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let device = Device::flex();
    let a = Tensor::<4>::zeros([1, 3, 4, 4], &device);
    let b = Tensor::<4>::zeros([1, 3, 4, 5], &device);
    let err = ssim_loss(a.clone(), b).unwrap_err();
    assert!(matches!(err, ObjectiveError::Shape { ref field, .. } if field == "ssim_loss y"));
    let tiny = Tensor::<4>::zeros([1, 3, 1, 4], &device);
    assert!(ssim_loss(tiny.clone(), tiny).is_err());
    let err = min_reprojection(vec![], vec![], MinReprojectionOptions::default()).unwrap_err();
    assert!(err.to_string().contains("at least one source"), "{err}");
    let e = Tensor::<4>::zeros([1, 1, 4, 4], &device);
    let err = min_reprojection(
        vec![e.clone(), e.clone()],
        vec![e],
        MinReprojectionOptions::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("2 warped, 1 identity"), "{err}");
}
