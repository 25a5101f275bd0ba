//! Training augmentation: horizontal flip and colour jitter, bit-exact with what Monodepth2
//! gets from torchvision's `ColorJitter` on PIL images.
//!
//! # What Monodepth2 does (`datasets/mono_dataset.py`)
//! ```text
//! do_color_aug = self.is_train and random.random() > 0.5
//! do_flip      = self.is_train and random.random() > 0.5
//! color_aug = transforms.ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1)
//! ```
//! Frames are flipped when read, resized, then `color_aug` is applied to the resized frame
//! and the network sees the jittered copy while the loss sees the plain one. We keep that
//! split ([`crate::snippet::Sample`] has both). Two deliberate differences:
//! - one jitter draw is applied to every frame of a snippet (the issue asks for this; recent
//!   torchvision would redraw the factors for each `color_aug(f)` call);
//! - the flip is applied after the resize. Pillow's Lanczos weights are mirror-symmetric
//!   about the output pixel centre, so flip∘resize and resize∘flip agree.
//!
//! # The random draw ([`draw_augmentation`])
//! From one ChaCha8 stream ([`sample_rng`]) in this order: `u_jitter`, `u_flip` (each uniform
//! in [0, 1); the op is applied when `u > 1 - p`, i.e. `u > 0.5` for Monodepth2's p = 0.5);
//! then, only when jitter is on, torchvision's `ColorJitter.get_params`: `fn_idx = randperm(4)`
//! (a Fisher–Yates shuffle of `[0, 1, 2, 3]` = brightness, contrast, saturation, hue), then
//! `b`, `c`, `s` uniform in `[1 - 0.2, 1 + 0.2)` and `h` uniform in `[-0.1, 0.1)`, as f32.
//! The values cannot equal torch's (a different generator); the distributions and the order
//! semantics are the same.
//!
//! # The four operations (torchvision `transforms/_functional_pil.py` -> Pillow)
//! - brightness: `ImageEnhance.Brightness(img).enhance(b)` = `Image.blend(black, img, b)`;
//! - contrast: `ImageEnhance.Contrast(img).enhance(c)` = `Image.blend(grey, img, c)`, with
//!   `grey` the constant image `int(mean(img.convert("L")) + 0.5)` (ImageStat mean, f64);
//! - saturation: `ImageEnhance.Color(img).enhance(s)` = `Image.blend(img.convert("L")
//!   .convert("RGB"), img, s)`;
//! - hue: `adjust_hue`: `img.convert("HSV")`, `H += np.array(h * 255).astype(np.uint8)`
//!   (uint8, wrapping), `convert("RGB")`.
//!
//! `Image.blend(a, b, alpha)` is libImaging/Blend.c with `alpha` a C `float`, per byte:
//! `t = (float)(a + alpha * (b - a))`; for `0 <= alpha <= 1` the result is `(UINT8)t`
//! (truncated, never rounded); otherwise it is clipped first: `t <= 0 -> 0`,
//! `t >= 255 -> 255`, else `(UINT8)t`. [`blend_u8`] is exactly that.
//!
//! RGB -> L is libImaging/Convert.c's ITU-R 601-2 luma in 16-bit fixed point:
//! `L = (R*19595 + G*38470 + B*7471 + 0x8000) >> 16` (weights 0.299/0.587/0.114 scaled by
//! 65536, rounded half up) — see [`rgb_to_l`].
//!
//! RGB <-> HSV is Convert.c's `rgb2hsv_row` / `hsv2rgb` (colorsys.py in 8 bits) with its
//! mixed float/double arithmetic reproduced — see [`rgb_to_hsv`] and [`hsv_to_rgb`]. The
//! round trip is lossy (H has 256 steps around the whole circle), so even a hue factor of
//! 0 changes saturated pixels by a few levels, exactly as in torchvision; greys are exact.
//!
//! The hue shift `np.array(h * 255).astype(np.uint8)` converts a negative double by
//! truncating towards zero and wrapping modulo 256 (x86-64 behaviour, NumPy 2):
//! `h = -0.05 -> -12.75 -> -12 -> 244`. See [`hue_shift_u8`].

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::decode::Rgb8Image;

/// One of torchvision's four colour-jitter operations, numbered as in its `fn_idx`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JitterOp {
    /// `fn_id == 0`
    Brightness = 0,
    /// `fn_id == 1`
    Contrast = 1,
    /// `fn_id == 2`
    Saturation = 2,
    /// `fn_id == 3`
    Hue = 3,
}

impl JitterOp {
    const ALL: [JitterOp; 4] = [
        JitterOp::Brightness,
        JitterOp::Contrast,
        JitterOp::Saturation,
        JitterOp::Hue,
    ];
}

/// The factors of one colour-jitter draw and the order they are applied in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JitterParams {
    /// Blend factor with black, 1 = unchanged.
    pub brightness: f32,
    /// Blend factor with the mean grey, 1 = unchanged.
    pub contrast: f32,
    /// Blend factor with the grey (L) image, 1 = unchanged.
    pub saturation: f32,
    /// Hue shift as a fraction of the hue circle, in [-0.5, 0.5]; 0 = no shift (but see the
    /// module docs: the HSV round trip still happens, as in torchvision).
    pub hue: f32,
    /// The application order (torchvision's `fn_idx`).
    pub order: [JitterOp; 4],
}

impl JitterParams {
    /// Factors that change nothing in the three blend operations, in torchvision's
    /// unshuffled order.
    pub fn identity() -> Self {
        JitterParams {
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
            order: JitterOp::ALL,
        }
    }
}

/// Ranges and probabilities of the augmentation. [`AugmentConfig::default`] is Monodepth2's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentConfig {
    /// Probability of a horizontal flip (0.5).
    pub flip_prob: f64,
    /// Probability of colour jitter (0.5).
    pub jitter_prob: f64,
    /// Brightness factor in `[max(0, 1 - b), 1 + b]` (b = 0.2).
    pub brightness: f32,
    /// Contrast factor in `[max(0, 1 - c), 1 + c]` (c = 0.2).
    pub contrast: f32,
    /// Saturation factor in `[max(0, 1 - s), 1 + s]` (s = 0.2).
    pub saturation: f32,
    /// Hue factor in `[-h, h]`, `h <= 0.5` (h = 0.1).
    pub hue: f32,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            flip_prob: 0.5,
            jitter_prob: 0.5,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.1,
        }
    }
}

/// What the augmentation of one sample does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentDraw {
    pub flip: bool,
    /// `None` when colour jitter was not drawn.
    pub jitter: Option<JitterParams>,
}

/// The random stream of sample `index` under `seed`: ChaCha8 seeded with `seed`, on stream
/// `index`. Streams are independent, so the draw of a sample never depends on which
/// samples were loaded before it (or on which worker loads it).
pub fn sample_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    rng
}

/// Draws flip and jitter for one sample (order of draws: see the module docs).
pub fn draw_augmentation(config: &AugmentConfig, rng: &mut ChaCha8Rng) -> AugmentDraw {
    let u_jitter: f64 = rng.random();
    let u_flip: f64 = rng.random();
    let do_jitter = u_jitter > 1.0 - config.jitter_prob;
    let flip = u_flip > 1.0 - config.flip_prob;
    let jitter = do_jitter.then(|| draw_jitter(config, rng));
    AugmentDraw { flip, jitter }
}

/// torchvision's `ColorJitter.get_params`: a random order, then b, c, s, h.
pub fn draw_jitter(config: &AugmentConfig, rng: &mut ChaCha8Rng) -> JitterParams {
    let mut order = JitterOp::ALL;
    order.shuffle(rng);
    let mut factor = |half_width: f32| -> f32 {
        let lo = (1.0 - half_width).max(0.0);
        let hi = 1.0 + half_width;
        if hi > lo {
            rng.random_range(lo..hi)
        } else {
            1.0
        }
    };
    let brightness = factor(config.brightness);
    let contrast = factor(config.contrast);
    let saturation = factor(config.saturation);
    let h = config.hue.clamp(0.0, 0.5);
    let hue = if h > 0.0 {
        rng.random_range(-h..h)
    } else {
        0.0
    };
    JitterParams {
        brightness,
        contrast,
        saturation,
        hue,
        order,
    }
}

/// Applies the jitter ops in `params.order` (torchvision's `ColorJitter.forward` loop).
pub fn apply_jitter(img: &Rgb8Image, params: &JitterParams) -> Rgb8Image {
    let mut out = img.clone();
    for op in params.order {
        match op {
            JitterOp::Brightness => adjust_brightness(&mut out, params.brightness),
            JitterOp::Contrast => adjust_contrast(&mut out, params.contrast),
            JitterOp::Saturation => adjust_saturation(&mut out, params.saturation),
            JitterOp::Hue => adjust_hue(&mut out, params.hue),
        }
    }
    out
}

/// Pillow's `Image.blend` on one byte: `degenerate * (1 - alpha) + value * alpha` computed
/// as `degenerate + alpha * (value - degenerate)` in f32 and truncated (clipped first when
/// `alpha` is outside [0, 1]). Blend.c, see the module docs.
#[inline]
pub fn blend_u8(degenerate: u8, value: u8, alpha: f32) -> u8 {
    let t = degenerate as f32 + alpha * (value as i32 - degenerate as i32) as f32;
    if (0.0..=1.0).contains(&alpha) {
        t as u8
    } else if t <= 0.0 {
        0
    } else if t >= 255.0 {
        255
    } else {
        t as u8
    }
}

/// Pillow's RGB -> L: `(R*19595 + G*38470 + B*7471 + 0x8000) >> 16` (Convert.c `L24`).
#[inline]
pub fn rgb_to_l(r: u8, g: u8, b: u8) -> u8 {
    ((r as u32 * 19595 + g as u32 * 38470 + b as u32 * 7471 + 0x8000) >> 16) as u8
}

/// A 256-entry table of `blend_u8(degenerate, v, alpha)` for v = 0..=255.
fn blend_table(degenerate: u8, alpha: f32) -> [u8; 256] {
    let mut lut = [0u8; 256];
    for (v, out) in lut.iter_mut().enumerate() {
        *out = blend_u8(degenerate, v as u8, alpha);
    }
    lut
}

/// `ImageEnhance.Brightness(img).enhance(factor)`: blend with black.
pub fn adjust_brightness(img: &mut Rgb8Image, factor: f32) {
    let lut = blend_table(0, factor);
    for v in img.data.iter_mut() {
        *v = lut[*v as usize];
    }
}

/// The grey level `ImageEnhance.Contrast` blends with: `int(mean(L) + 0.5)`, the mean over
/// all pixels of the L-converted image, in f64 (ImageStat computes it from the histogram).
pub fn contrast_mean(img: &Rgb8Image) -> u8 {
    let n = img.width as u64 * img.height as u64;
    if n == 0 {
        return 0;
    }
    let sum: u64 = img
        .data
        .chunks_exact(3)
        .map(|p| rgb_to_l(p[0], p[1], p[2]) as u64)
        .sum();
    ((sum as f64 / n as f64) + 0.5) as u8
}

/// `ImageEnhance.Contrast(img).enhance(factor)`: blend with the mean grey.
pub fn adjust_contrast(img: &mut Rgb8Image, factor: f32) {
    let lut = blend_table(contrast_mean(img), factor);
    for v in img.data.iter_mut() {
        *v = lut[*v as usize];
    }
}

/// `ImageEnhance.Color(img).enhance(factor)`: blend each pixel with its own L grey.
/// Through a table of every (grey, value) pair when the image has more bytes than the table,
/// since the blend is a function of those two bytes.
pub fn adjust_saturation(img: &mut Rgb8Image, factor: f32) {
    if img.data.len() <= 1 << 16 {
        for p in img.data.chunks_exact_mut(3) {
            let l = rgb_to_l(p[0], p[1], p[2]);
            for c in p.iter_mut() {
                *c = blend_u8(l, *c, factor);
            }
        }
        return;
    }
    let mut table = vec![0u8; 1 << 16];
    for (l, row) in table.chunks_exact_mut(256).enumerate() {
        row.copy_from_slice(&blend_table(l as u8, factor));
    }
    for p in img.data.chunks_exact_mut(3) {
        let row = &table[(rgb_to_l(p[0], p[1], p[2]) as usize) << 8..][..256];
        for c in p.iter_mut() {
            *c = row[*c as usize];
        }
    }
}

/// The uint8 added to H: `np.array(hue_factor * 255).astype(np.uint8)`, i.e. the f64
/// product truncated towards zero, modulo 256.
pub fn hue_shift_u8(hue_factor: f32) -> u8 {
    let t = (hue_factor as f64 * 255.0).trunc() as i64;
    t.rem_euclid(256) as u8
}

/// torchvision's PIL `adjust_hue`: RGB -> HSV, H += shift (wrapping), HSV -> RGB, through
/// [`HsvTables`] (the same bytes as [`rgb_to_hsv`] and [`hsv_to_rgb`], without their seven
/// divisions per pixel).
pub fn adjust_hue(img: &mut Rgb8Image, hue_factor: f32) {
    let shift = hue_shift_u8(hue_factor);
    let t = HsvTables::get();
    for p in img.data.chunks_exact_mut(3) {
        let [h, s, v] = t.rgb_to_hsv(p[0], p[1], p[2]);
        let rgb = t.hsv_to_rgb(h.wrapping_add(shift), s, v);
        p.copy_from_slice(&rgb);
    }
}

/// Pillow's HSV conversions as table lookups, built once per process from the formulas
/// ([`rgb_to_hsv`], [`hsv_to_rgb`]), so every byte is theirs.
///
/// RGB -> HSV: S depends on (max, max - min) only; H on which channel is the largest (ties:
/// R, then G, as Pillow checks), which of the other two is the smallest, the other one's
/// distance below the maximum, and max - min: every term of Pillow's formula is such a
/// difference. HSV -> RGB: the divisions depend on H alone (`h * 6 / 255`) or on S alone
/// (`s / 255`).
pub struct HsvTables {
    /// `[max][max - min]`.
    saturation: Box<[u8]>,
    /// `[case][max - min][distance]`, case = 2 × largest channel + (smallest is the later of
    /// the other two).
    hue: Box<[u8]>,
    /// Per H: the sector `floor(h * 6 / 255)` and its fraction, as Pillow computes them.
    sector: [(i32, f32); 256],
    /// Per S: `s / 255` as a C float.
    fs: [f32; 256],
}

impl HsvTables {
    /// The process's tables.
    pub fn get() -> &'static HsvTables {
        static TABLES: std::sync::OnceLock<HsvTables> = std::sync::OnceLock::new();
        TABLES.get_or_init(HsvTables::build)
    }

    fn build() -> HsvTables {
        let mut saturation = vec![0u8; 1 << 16].into_boxed_slice();
        for max in 1..=255usize {
            for cr in 1..=max {
                saturation[max << 8 | cr] =
                    rgb_to_hsv(max as u8, (max - cr) as u8, (max - cr) as u8)[1];
            }
        }
        // One pixel per entry with min 0 and max cr (the hue only sees differences).
        let mut hue = vec![0u8; 6 << 16].into_boxed_slice();
        for cr in 1..=255u8 {
            for d in 0..=cr {
                let o = cr - d;
                let pixels = [
                    [cr, o, 0], // R largest, B smallest
                    [cr, 0, o], // R largest, G smallest
                    [o, cr, 0], // G largest, B smallest
                    [0, cr, o], // G largest, R smallest
                    [o, 0, cr], // B largest, G smallest
                    [0, o, cr], // B largest, R smallest
                ];
                for (case, [r, g, b]) in pixels.into_iter().enumerate() {
                    hue[case << 16 | (cr as usize) << 8 | d as usize] = rgb_to_hsv(r, g, b)[0];
                }
            }
        }
        HsvTables {
            saturation,
            hue,
            sector: std::array::from_fn(|h| hue_sector(h as u8)),
            fs: std::array::from_fn(|s| saturation_fraction(s as u8)),
        }
    }

    /// [`rgb_to_hsv`] by lookup.
    #[inline]
    pub fn rgb_to_hsv(&self, r: u8, g: u8, b: u8) -> [u8; 3] {
        let max = r.max(g).max(b);
        let min = r.min(g).min(b);
        if max == min {
            return [0, 0, max];
        }
        let cr = max - min;
        // (case, the other channel's distance below the maximum); Pillow picks R, then G.
        let (case, d) = if r == max {
            if b == min {
                (0, max - g)
            } else {
                (1, max - b)
            }
        } else if g == max {
            if b == min {
                (2, max - r)
            } else {
                (3, max - b)
            }
        } else if g == min {
            (4, max - r)
        } else {
            (5, max - g)
        };
        let h = self.hue[case << 16 | (cr as usize) << 8 | d as usize];
        [h, self.saturation[(max as usize) << 8 | cr as usize], max]
    }

    /// [`hsv_to_rgb`] without its divisions.
    #[inline]
    pub fn hsv_to_rgb(&self, h: u8, s: u8, v: u8) -> [u8; 3] {
        if s == 0 {
            return [v, v, v];
        }
        let (i, f) = self.sector[h as usize];
        rgb_from_sector(i, f, self.fs[s as usize], v)
    }
}

#[inline]
fn clip8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// Pillow's `rgb2hsv_row` (Convert.c), with its C types: `float` intermediates, `double`
/// constants (`2.0`, `6.0`, `255.0`), `(int)` truncation.
pub fn rgb_to_hsv(r: u8, g: u8, b: u8) -> [u8; 3] {
    let maxc = r.max(g).max(b);
    let minc = r.min(g).min(b);
    if maxc == minc {
        return [0, 0, maxc];
    }
    let cr = (maxc - minc) as f32;
    let s = cr / maxc as f32;
    let rc = (maxc - r) as f32 / cr;
    let gc = (maxc - g) as f32 / cr;
    let bc = (maxc - b) as f32 / cr;
    let h: f32 = if r == maxc {
        bc - gc
    } else if g == maxc {
        (2.0f64 + rc as f64 - bc as f64) as f32
    } else {
        (4.0f64 + gc as f64 - rc as f64) as f32
    };
    // C `fmod(h / 6.0 + 1.0, 1.0)`. The argument lies in [5/6, 2) (h in [-1, 5]), where
    // `x - 1.0` is exact (Sterbenz), so this equals fmod without the libm call.
    let x = h as f64 / 6.0 + 1.0;
    let h = (if x >= 1.0 { x - 1.0 } else { x }) as f32;
    let uh = clip8((h as f64 * 255.0) as i32);
    let us = clip8((s as f64 * 255.0) as i32);
    [uh, us, maxc]
}

/// C's `round` (half away from zero) of a non-negative `x` below 2^31, as the integer. The
/// baseline x86-64 target has no rounding instruction (SSE4.1), so `f64::round` is a libm
/// call; the truncating conversion and the exact fractional part `x - trunc(x)` give the
/// same result without it.
#[inline]
fn round_non_negative(x: f64) -> i32 {
    let t = x as i32;
    t + (x - t as f64 >= 0.5) as i32
}

/// Pillow's `hsv2rgb` (Convert.c), with its C types (`round` = half away from zero).
pub fn hsv_to_rgb(h: u8, s: u8, v: u8) -> [u8; 3] {
    if s == 0 {
        return [v, v, v];
    }
    let (i, f) = hue_sector(h);
    rgb_from_sector(i, f, saturation_fraction(s), v)
}

/// Pillow's hue sector `floor(h * 6 / 255)` and the fraction of it, in its C types.
#[inline]
fn hue_sector(h: u8) -> (i32, f32) {
    let h6 = h as f32 as f64 * 6.0 / 255.0;
    // `floor`: h6 is in [0, 6], so truncation is the same.
    let i = h6 as i32;
    (i, (h6 - i as f32 as f64) as f32)
}

/// `s / 255` as Pillow's C float.
#[inline]
fn saturation_fraction(s: u8) -> f32 {
    (s as f32 as f64 / 255.0) as f32
}

/// The end of Pillow's `hsv2rgb`: the colour of hue sector `i` at fraction `f` of it, with
/// saturation `fs` in [0, 1] and value `v`.
#[inline]
fn rgb_from_sector(i: i32, f: f32, fs: f32, v: u8) -> [u8; 3] {
    let vf = v as f32 as f64;
    // Every product below is in [0, 255]: fs and f lie in [0, 1].
    let p = clip8(round_non_negative(vf * (1.0 - fs as f64)));
    // `fs * f` is float * float in C (an f32 product); `1.0 - f` is a double.
    let q = clip8(round_non_negative(vf * (1.0 - (fs * f) as f64)));
    let t = clip8(round_non_negative(
        vf * (1.0 - fs as f64 * (1.0 - f as f64)),
    ));
    match i % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The formula as first written, with libm's `round` and `floor`.
    fn hsv_to_rgb_libm(h: u8, s: u8, v: u8) -> [u8; 3] {
        if s == 0 {
            return [v, v, v];
        }
        let h6 = h as f32 as f64 * 6.0 / 255.0;
        let i = h6.floor() as i32;
        let f = (h6 - i as f32 as f64) as f32;
        let fs = (s as f32 as f64 / 255.0) as f32;
        let vf = v as f32 as f64;
        let p = clip8((vf * (1.0 - fs as f64)).round() as i32);
        let q = clip8((vf * (1.0 - (fs * f) as f64)).round() as i32);
        let t = clip8((vf * (1.0 - fs as f64 * (1.0 - f as f64))).round() as i32);
        match i % 6 {
            0 => [v, t, p],
            1 => [q, v, p],
            2 => [p, v, t],
            3 => [p, q, v],
            4 => [t, p, v],
            _ => [v, p, q],
        }
    }

    #[test]
    fn hsv_to_rgb_without_libm_matches_it_on_every_input() {
        for h in 0..=255u8 {
            for s in 0..=255u8 {
                for v in 0..=255u8 {
                    assert_eq!(
                        hsv_to_rgb(h, s, v),
                        hsv_to_rgb_libm(h, s, v),
                        "h {h} s {s} v {v}"
                    );
                }
            }
        }
    }

    #[test]
    fn saturation_through_the_table_is_the_per_pixel_blend() {
        // 200x120 pixels: more bytes than the table, so the table path runs.
        let (width, height) = (200usize, 120usize);
        let mut state = 12345u32;
        let data: Vec<u8> = (0..width * height * 3)
            .map(|_| {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                (state >> 24) as u8
            })
            .collect();
        let img = Rgb8Image {
            width: width as u32,
            height: height as u32,
            data,
        };
        for factor in [0.0, 0.8, 1.0, 1.17, 2.5] {
            let mut fast = img.clone();
            adjust_saturation(&mut fast, factor);
            let mut want = img.data.clone();
            for p in want.chunks_exact_mut(3) {
                let l = rgb_to_l(p[0], p[1], p[2]);
                for c in p.iter_mut() {
                    *c = blend_u8(l, *c, factor);
                }
            }
            assert!(fast.data == want, "saturation {factor}");
        }
    }

    #[test]
    fn the_hsv_tables_give_the_formulas_bytes_on_every_input() {
        let t = HsvTables::get();
        for a in 0..=255u8 {
            for b in 0..=255u8 {
                for c in 0..=255u8 {
                    assert_eq!(
                        t.rgb_to_hsv(a, b, c),
                        rgb_to_hsv(a, b, c),
                        "rgb {a} {b} {c}"
                    );
                    assert_eq!(
                        t.hsv_to_rgb(a, b, c),
                        hsv_to_rgb(a, b, c),
                        "hsv {a} {b} {c}"
                    );
                }
            }
        }
    }

    #[test]
    fn round_non_negative_is_half_away_from_zero() {
        for x in [
            0.0,
            0.25,
            0.5,
            0.49999999999999994,
            1.5,
            2.5,
            254.49999999999997,
            254.5,
        ] {
            assert_eq!(round_non_negative(x), x.round() as i32, "{x}");
        }
    }
}
