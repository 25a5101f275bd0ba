//! Colour jitter against values of Pillow 13 / torchvision's PIL path, and the
//! determinism of the random draw.
//!
//! The expected pixels were worked out from the formulas in `src/augment.rs` (Blend.c's
//! truncating blend, Convert.c's L24 luma and HSV code) and agree with what
//! `ImageEnhance.{Brightness,Contrast,Color}(img).enhance(f)` and torchvision's
//! `adjust_hue` print for the same 1x6 image; the derivation of some is spelled out.

use scipad_data::augment::{
    adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation, apply_jitter, blend_u8,
    contrast_mean, draw_augmentation, draw_jitter, hsv_to_rgb, hue_shift_u8, rgb_to_hsv, rgb_to_l,
    sample_rng, AugmentConfig, JitterOp, JitterParams,
};
use scipad_data::decode::Rgb8Image;

const PIXELS: [[u8; 3]; 6] = [
    [200, 100, 50],
    [10, 20, 30],
    [255, 10, 0],
    [128, 128, 128],
    [0, 255, 128],
    [37, 201, 99],
];

fn row() -> Rgb8Image {
    Rgb8Image::from_raw(6, 1, PIXELS.concat()).unwrap()
}

fn pixels(img: &Rgb8Image) -> Vec<[u8; 3]> {
    img.data
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]])
        .collect()
}

#[test]
fn luma_is_pillows_fixed_point_601() {
    // (200*19595 + 100*38470 + 50*7471 + 32768) >> 16 = 8_135_318 >> 16 = 124
    let l: Vec<u8> = PIXELS.iter().map(|p| rgb_to_l(p[0], p[1], p[2])).collect();
    assert_eq!(l, vec![124, 18, 82, 128, 164, 140]);
    // Greys keep their level: the weights sum to 65536.
    for v in [0u8, 1, 127, 254, 255] {
        assert_eq!(rgb_to_l(v, v, v), v);
    }
}

#[test]
fn blend_truncates_and_clips_like_blend_c() {
    // In [0, 1]: truncation, 0 + 0.85 * 25 = 21.25 -> 21; 0 + 0.85 * 255 = 216.75 -> 216.
    assert_eq!(blend_u8(0, 25, 0.85), 21);
    assert_eq!(blend_u8(0, 255, 0.85), 216);
    // Extrapolation: clipped, then truncated. 109 + 1.2 * (10 - 109) = -9.8 -> 0.
    assert_eq!(blend_u8(109, 10, 1.2), 0);
    assert_eq!(blend_u8(0, 250, 1.2), 255);
    assert_eq!(blend_u8(0, 100, 1.2), 120);
    // alpha = 1 returns the image, alpha = 0 the degenerate one.
    assert_eq!(blend_u8(77, 200, 1.0), 200);
    assert_eq!(blend_u8(77, 200, 0.0), 77);
}

#[test]
fn brightness_matches_pil() {
    let mut a = row();
    adjust_brightness(&mut a, 1.2);
    assert_eq!(
        pixels(&a),
        vec![
            [240, 120, 60],
            [12, 24, 36],
            [255, 12, 0],
            [153, 153, 153],
            [0, 255, 153],
            [44, 241, 118]
        ]
    );
    let mut b = row();
    adjust_brightness(&mut b, 0.85);
    assert_eq!(
        pixels(&b),
        vec![
            [170, 85, 42],
            [8, 17, 25],
            [216, 8, 0],
            [108, 108, 108],
            [0, 216, 108],
            [31, 170, 84]
        ]
    );
}

#[test]
fn contrast_matches_pil() {
    // mean(L) = (124 + 18 + 82 + 128 + 164 + 140) / 6 = 109.33 -> int(109.83) = 109.
    assert_eq!(contrast_mean(&row()), 109);
    let mut a = row();
    adjust_contrast(&mut a, 1.2);
    assert_eq!(
        pixels(&a),
        vec![
            [218, 98, 38],
            [0, 2, 14],
            [255, 0, 0],
            [131, 131, 131],
            [0, 255, 131],
            [22, 219, 97]
        ]
    );
    let mut b = row();
    adjust_contrast(&mut b, 0.8);
    assert_eq!(
        pixels(&b),
        vec![
            [181, 101, 61],
            [29, 37, 45],
            [225, 29, 21],
            [124, 124, 124],
            [21, 225, 124],
            [51, 182, 101]
        ]
    );
}

#[test]
fn saturation_matches_pil() {
    let mut a = row();
    adjust_saturation(&mut a, 1.2);
    assert_eq!(
        pixels(&a),
        vec![
            [215, 95, 35],
            [8, 20, 32],
            [255, 0, 0],
            [128, 128, 128],
            [0, 255, 120],
            [16, 213, 90]
        ]
    );
    let mut b = row();
    adjust_saturation(&mut b, 0.8);
    assert_eq!(
        pixels(&b),
        vec![
            [184, 104, 64],
            [11, 19, 27],
            [220, 24, 16],
            [128, 128, 128],
            [32, 236, 135],
            [57, 188, 107]
        ]
    );
}

#[test]
fn hsv_matches_pil_convert() {
    let hsv: Vec<[u8; 3]> = PIXELS
        .iter()
        .map(|p| rgb_to_hsv(p[0], p[1], p[2]))
        .collect();
    assert_eq!(
        hsv,
        vec![
            [14, 191, 200],
            [148, 170, 30],
            [1, 255, 255],
            [0, 0, 128],
            [106, 255, 255],
            [101, 208, 201]
        ]
    );
    // (255, 10, 0): h = (bc - gc) / 6 = (1 - 245/255) / 6 = 0.00654 -> (int)(1.67) = 1;
    // back: i = 0, f = 6/255, t = round(255 * f) = 6, so G comes back as 6, not 10.
    assert_eq!(hsv_to_rgb(1, 255, 255), [255, 6, 0]);
}

#[test]
fn hue_shift_is_numpys_uint8_cast() {
    assert_eq!(hue_shift_u8(0.0), 0);
    assert_eq!(hue_shift_u8(0.1), 25); // 25.5 -> 25
    assert_eq!(hue_shift_u8(-0.05), 244); // -12.75 -> -12 -> 244
    assert_eq!(hue_shift_u8(-0.1), 231); // -25.5 -> -25 -> 231
    assert_eq!(hue_shift_u8(-0.001), 0); // -0.255 -> 0
}

#[test]
fn hue_matches_torchvision_pil() {
    let mut a = row();
    adjust_hue(&mut a, 0.1);
    assert_eq!(
        pixels(&a),
        vec![
            [200, 188, 50],
            [11, 10, 30],
            [255, 156, 0],
            [128, 128, 128],
            [0, 234, 255],
            [37, 201, 195]
        ]
    );
    let mut b = row();
    adjust_hue(&mut b, -0.05);
    assert_eq!(
        pixels(&b),
        vec![
            [200, 57, 50],
            [10, 26, 30],
            [255, 0, 60],
            [128, 128, 128],
            [0, 255, 54],
            [37, 201, 52]
        ]
    );
    // A zero shift is still PIL's lossy HSV round trip: only (255,10,0) and (0,255,128) move.
    let mut c = row();
    adjust_hue(&mut c, 0.0);
    assert_eq!(
        pixels(&c),
        vec![
            [200, 100, 50],
            [10, 20, 30],
            [255, 6, 0],
            [128, 128, 128],
            [0, 255, 126],
            [37, 201, 99]
        ]
    );
}

#[test]
fn identity_factors_leave_pixels_unchanged() {
    // Brightness, contrast and saturation at 1 are exact identities (Blend.c returns the
    // image for alpha = 1); the hue op at 0 is exact on greys and on colours whose hue
    // survives 8-bit quantisation, which is what torchvision does too.
    let img = row();
    let mut x = img.clone();
    adjust_brightness(&mut x, 1.0);
    adjust_contrast(&mut x, 1.0);
    adjust_saturation(&mut x, 1.0);
    assert_eq!(x, img);

    let greys =
        Rgb8Image::from_raw(4, 1, vec![0, 0, 0, 1, 1, 1, 128, 128, 128, 255, 255, 255]).unwrap();
    for order in [
        JitterParams::identity().order,
        [
            JitterOp::Hue,
            JitterOp::Saturation,
            JitterOp::Contrast,
            JitterOp::Brightness,
        ],
    ] {
        let p = JitterParams {
            order,
            ..JitterParams::identity()
        };
        assert_eq!(apply_jitter(&greys, &p), greys);
    }
    // Colours whose PIL HSV round trip is exact stay exact through the whole jitter.
    let stable = Rgb8Image::from_raw(3, 1, vec![200, 100, 50, 10, 20, 30, 37, 201, 99]).unwrap();
    assert_eq!(apply_jitter(&stable, &JitterParams::identity()), stable);
}

#[test]
fn order_matters_and_is_followed() {
    let img = row();
    let p1 = JitterParams {
        brightness: 1.2,
        contrast: 0.8,
        saturation: 1.0,
        hue: 0.0,
        order: [
            JitterOp::Brightness,
            JitterOp::Contrast,
            JitterOp::Saturation,
            JitterOp::Hue,
        ],
    };
    let p2 = JitterParams {
        order: [
            JitterOp::Contrast,
            JitterOp::Brightness,
            JitterOp::Saturation,
            JitterOp::Hue,
        ],
        ..p1
    };
    // Sequential application by hand.
    let mut by_hand = img.clone();
    adjust_brightness(&mut by_hand, 1.2);
    adjust_contrast(&mut by_hand, 0.8);
    adjust_saturation(&mut by_hand, 1.0);
    adjust_hue(&mut by_hand, 0.0);
    assert_eq!(apply_jitter(&img, &p1), by_hand);
    assert_ne!(apply_jitter(&img, &p1), apply_jitter(&img, &p2));
}

#[test]
fn draws_are_deterministic_per_seed_and_index() {
    let cfg = AugmentConfig::default();
    let a = draw_augmentation(&cfg, &mut sample_rng(7, 3));
    let b = draw_augmentation(&cfg, &mut sample_rng(7, 3));
    assert_eq!(a, b);
    // Over many indices the draws differ and have the right ranges and frequencies.
    let draws: Vec<_> = (0..400)
        .map(|i| draw_augmentation(&cfg, &mut sample_rng(7, i)))
        .collect();
    let flips = draws.iter().filter(|d| d.flip).count();
    let jitters = draws.iter().filter(|d| d.jitter.is_some()).count();
    assert!((140..260).contains(&flips), "flip p = 0.5, got {flips}/400");
    assert!(
        (140..260).contains(&jitters),
        "jitter p = 0.5, got {jitters}/400"
    );
    let mut orders = std::collections::HashSet::new();
    for d in &draws {
        if let Some(j) = d.jitter {
            for f in [j.brightness, j.contrast, j.saturation] {
                assert!((0.8..1.2).contains(&f), "factor {f}");
            }
            assert!((-0.1..0.1).contains(&j.hue), "hue {}", j.hue);
            let mut sorted = j.order.map(|o| o as u8);
            sorted.sort();
            assert_eq!(sorted, [0, 1, 2, 3]);
            orders.insert(j.order);
        }
    }
    assert!(
        orders.len() > 12,
        "randperm(4) should reach most of the 24 orders, got {}",
        orders.len()
    );
    // Another seed gives another sequence.
    let other: Vec<_> = (0..400)
        .map(|i| draw_augmentation(&cfg, &mut sample_rng(8, i)))
        .collect();
    assert_ne!(draws, other);
    // draw_jitter alone is deterministic too.
    assert_eq!(
        draw_jitter(&cfg, &mut sample_rng(1, 1)),
        draw_jitter(&cfg, &mut sample_rng(1, 1))
    );
}

/// Runs the real Pillow (python3 + Pillow + NumPy) on a random image and compares every
/// jitter op bit for bit. Not part of CI, which has no Pillow:
/// `cargo test -p scipad-data --test pipeline_augment -- --ignored`.
#[test]
#[ignore = "needs python3 with Pillow and NumPy"]
fn every_op_matches_real_pillow_on_a_random_image() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (61u32, 37u32);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let data: Vec<u8> = (0..w * h * 3).map(|_| rng.random()).collect();
    let img = Rgb8Image::from_raw(w, h, data).unwrap();
    let raw = dir.path().join("in.rgb");
    std::fs::write(&raw, &img.data).unwrap();
    let cases: [(&str, f32); 10] = [
        ("brightness", 1.17),
        ("brightness", 0.83),
        ("contrast", 1.19),
        ("contrast", 0.81),
        ("saturation", 1.13),
        ("saturation", 0.87),
        ("hue", 0.0),
        ("hue", 0.093),
        ("hue", -0.071),
        ("hue", -0.0031),
    ];
    let script = r#"
import sys, numpy as np
from PIL import Image, ImageEnhance
w, h, src = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
img = Image.frombytes('RGB', (w, h), open(src, 'rb').read())
for i, arg in enumerate(sys.argv[4:]):
    op, f = arg.split('=')
    f = float(np.float32(f))
    if op == 'brightness': out = ImageEnhance.Brightness(img).enhance(f)
    elif op == 'contrast': out = ImageEnhance.Contrast(img).enhance(f)
    elif op == 'saturation': out = ImageEnhance.Color(img).enhance(f)
    else:
        hh, s, v = img.convert('HSV').split()
        nh = np.array(hh, dtype=np.uint8)
        nh += np.array(f * 255).astype(np.uint8)
        out = Image.merge('HSV', (Image.fromarray(nh, 'L'), s, v)).convert('RGB')
    open(src + '.%d' % i, 'wb').write(out.tobytes())
"#;
    let mut cmd = std::process::Command::new("python3");
    cmd.arg("-c")
        .arg(script)
        .arg(w.to_string())
        .arg(h.to_string())
        .arg(&raw);
    for (op, f) in &cases {
        cmd.arg(format!("{op}={f}"));
    }
    let status = cmd.status().expect("python3 runs");
    assert!(
        status.success(),
        "the Pillow script failed (is Pillow installed?)"
    );
    for (i, (op, f)) in cases.iter().enumerate() {
        let expected = std::fs::read(raw.with_extension(format!("rgb.{i}"))).unwrap();
        let mut ours = img.clone();
        match *op {
            "brightness" => adjust_brightness(&mut ours, *f),
            "contrast" => adjust_contrast(&mut ours, *f),
            "saturation" => adjust_saturation(&mut ours, *f),
            _ => adjust_hue(&mut ours, *f),
        }
        let n_diff = ours
            .data
            .iter()
            .zip(&expected)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(n_diff, 0, "{op}({f}): {n_diff} bytes differ from Pillow");
    }
}
