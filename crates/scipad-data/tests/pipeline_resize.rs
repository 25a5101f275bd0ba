//! The Lanczos resize against an independent f64 implementation of Pillow's
//! `Image.resize(size, Image.LANCZOS)` (libImaging/Resample.c), within one grey level.

use scipad_data::decode::{decode_file, Rgb8Image};
use scipad_data::resize::{resize_lanczos3, LanczosResizer};

/// Pillow's `lanczos_filter`: `sinc(x) * sinc(x / 3)` on `[-3, 3)`.
fn lanczos3(x: f64) -> f64 {
    fn sinc(x: f64) -> f64 {
        if x == 0.0 {
            1.0
        } else {
            let px = x * std::f64::consts::PI;
            px.sin() / px
        }
    }
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs`: for each output index, `(xmin, normalised weights)`.
fn pillow_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 3.0 * filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C `(int)` truncates towards zero; negative values are clamped to 0 anyway.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut w: Vec<f64> = (xmin..xmax)
                .map(|x| lanczos3((x as f64 - center + 0.5) * ss))
                .collect();
            let total: f64 = w.iter().sum();
            if total != 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            (xmin, w)
        })
        .collect()
}

fn round_clip(v: f64) -> u8 {
    (v + 0.5).floor().clamp(0.0, 255.0) as u8
}

/// Horizontal pass, then vertical pass, with an 8-bit image in between (as Pillow).
fn pillow_resize_f64(src: &Rgb8Image, out_w: usize, out_h: usize) -> Rgb8Image {
    let (w, h) = (src.width as usize, src.height as usize);
    let hc = pillow_coeffs(w, out_w);
    let vc = pillow_coeffs(h, out_h);
    let mut tmp = vec![0u8; h * out_w * 3];
    for y in 0..h {
        for (ox, (xmin, ws)) in hc.iter().enumerate() {
            for c in 0..3 {
                let s: f64 = ws
                    .iter()
                    .enumerate()
                    .map(|(k, wk)| wk * src.data[(y * w + xmin + k) * 3 + c] as f64)
                    .sum();
                tmp[(y * out_w + ox) * 3 + c] = round_clip(s);
            }
        }
    }
    let mut out = vec![0u8; out_h * out_w * 3];
    for (oy, (ymin, ws)) in vc.iter().enumerate() {
        for x in 0..out_w {
            for c in 0..3 {
                let s: f64 = ws
                    .iter()
                    .enumerate()
                    .map(|(k, wk)| wk * tmp[((ymin + k) * out_w + x) * 3 + c] as f64)
                    .sum();
                out[(oy * out_w + x) * 3 + c] = round_clip(s);
            }
        }
    }
    Rgb8Image::from_raw(out_w as u32, out_h as u32, out).unwrap()
}

/// A deterministic, high-contrast texture: stripes, a checkerboard and hashed noise, so
/// that ringing and clipping of the Lanczos lobes are exercised.
fn texture(w: u32, h: u32) -> Rgb8Image {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            let hash = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663))
                .wrapping_mul(2_654_435_761);
            let noise = (hash >> 24) as u8;
            let checker = if ((x / 3) + (y / 3)) % 2 == 0 { 255 } else { 0 };
            let stripe = ((x * 255) / w.max(1)) as u8;
            data.extend_from_slice(&[checker, stripe, noise]);
        }
    }
    Rgb8Image::from_raw(w, h, data).unwrap()
}

fn max_abs_diff(a: &Rgb8Image, b: &Rgb8Image) -> (u8, usize) {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let mut max = 0u8;
    let mut n_diff = 0;
    for (x, y) in a.data.iter().zip(&b.data) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        n_diff += (d > 0) as usize;
    }
    (max, n_diff)
}

fn check(src: &Rgb8Image, out_w: u32, out_h: u32) {
    check_within(src, out_w, out_h, 1)
}

fn check_within(src: &Rgb8Image, out_w: u32, out_h: u32, tolerance: u8) {
    let ours = resize_lanczos3(src, out_w, out_h).unwrap();
    let reference = pillow_resize_f64(src, out_w as usize, out_h as usize);
    let (max, n_diff) = max_abs_diff(&ours, &reference);
    assert!(
        max <= tolerance,
        "{}x{} -> {out_w}x{out_h}: max |ours - pillow| = {max} (> {tolerance}), {n_diff} values differ",
        src.width,
        src.height
    );
    // Off-by-one values must stay rare, or the filter is not Pillow's.
    assert!(
        n_diff * 20 < ours.data.len(),
        "{n_diff} of {} values differ by one",
        ours.data.len()
    );
}

#[test]
fn downsample_matches_pillow_within_one_level() {
    check(&texture(130, 40), 48, 16); // ~2.7x down, like 1242 -> 640 is ~1.9x
    check(&texture(97, 31), 40, 19); // non-integer scales, odd sizes
}

#[test]
fn upsample_matches_pillow_within_two_levels() {
    // Upsampling (not a training path) keeps the kernel narrow, so single coefficients
    // approach 1 and fast_image_resize's adaptive precision drops to ~14 bits (Pillow: 22);
    // an intermediate off by one can then become two after the second pass.
    check_within(&texture(23, 11), 64, 30, 2);
}

#[test]
fn kitti_size_matches_pillow_within_one_level() {
    // The production case: a full 375x1242 KITTI frame to 192x640.
    check(&texture(1242, 375), 640, 192);
}

#[test]
fn real_photo_matches_pillow_within_one_level() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/images/monodepth2_test_image.jpg");
    if !path.exists() {
        eprintln!(
            "skipping: {} not found (shared reference data absent)",
            path.display()
        );
        return;
    }
    let photo = decode_file(&path).unwrap();
    assert_eq!((photo.width, photo.height), (638, 235));
    check(&photo, 320, 96);
}

#[test]
fn constant_image_stays_constant_and_same_size_is_a_copy() {
    let flat = Rgb8Image::filled(50, 20, [13, 200, 77]);
    let out = resize_lanczos3(&flat, 17, 9).unwrap();
    assert!(out.data.chunks_exact(3).all(|p| p == [13, 200, 77]));
    let img = texture(20, 10);
    assert_eq!(LanczosResizer::new().resize(&img, 20, 10).unwrap(), img);
    assert!(LanczosResizer::new().resize(&img, 0, 10).is_err());
}

/// Compares with the real Pillow (python3 + Pillow) at the production size. Not part of
/// CI, which has no Pillow: `cargo test -p scipad-data --test pipeline_resize -- --ignored`.
#[test]
#[ignore = "needs python3 with Pillow"]
fn matches_real_pillow_at_kitti_size() {
    let dir = tempfile::tempdir().unwrap();
    let src = texture(1242, 375);
    let raw = dir.path().join("in.rgb");
    std::fs::write(&raw, &src.data).unwrap();
    let script = r#"
import sys
from PIL import Image
src = sys.argv[1]
img = Image.frombytes('RGB', (1242, 375), open(src, 'rb').read())
open(src + '.out', 'wb').write(img.resize((640, 192), Image.LANCZOS).tobytes())
"#;
    let status = std::process::Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&raw)
        .status()
        .unwrap();
    assert!(
        status.success(),
        "the Pillow script failed (is Pillow installed?)"
    );
    let pil = Rgb8Image::from_raw(
        640,
        192,
        std::fs::read(raw.with_extension("rgb.out")).unwrap(),
    )
    .unwrap();
    let ours = resize_lanczos3(&src, 640, 192).unwrap();
    let (max, n_diff) = max_abs_diff(&ours, &pil);
    eprintln!(
        "ours vs Pillow: max diff {max}, {n_diff} of {} values differ",
        ours.data.len()
    );
    assert!(max <= 1, "max diff {max}");
    let (max_ref, _) = max_abs_diff(&pillow_resize_f64(&src, 640, 192), &pil);
    assert!(
        max_ref <= 1,
        "the f64 reference itself is {max_ref} levels from Pillow"
    );
}
