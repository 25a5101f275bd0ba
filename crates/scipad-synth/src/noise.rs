//! Procedural textures: hashed value noise and band-limited fractal sums of it.
//!
//! Every texture is a pure function of (seed, surface coordinates), so a static point has
//! the same albedo in every frame. [`fbm`] drops the octaves whose wavelength is below a few
//! pixel footprints (a cheap analytic anti-aliasing, like a mip-map): the camera would
//! average them away anyway, and leaving them in makes far surfaces alias into noise that
//! no warp can reproduce.

use crate::math::smoothstep;

/// SplitMix64 finaliser: a good 64-bit mix for lattice hashing.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Uniform value in [0, 1) for an integer lattice point.
pub fn hash2(seed: u64, x: i64, y: i64) -> f64 {
    let h = mix64(seed ^ mix64((x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ mix64(y as u64)));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

fn quintic(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Value noise in [0, 1] with C2-smooth (quintic) interpolation between lattice values.
pub fn value2(seed: u64, x: f64, y: f64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let (tx, ty) = (quintic(x - xf), quintic(y - yf));
    let a = hash2(seed, ix, iy);
    let b = hash2(seed, ix + 1, iy);
    let c = hash2(seed, ix, iy + 1);
    let d = hash2(seed, ix + 1, iy + 1);
    let ab = a + (b - a) * tx;
    let cd = c + (d - c) * tx;
    ab + (cd - ab) * ty
}

/// Band-limited fractal noise, zero mean, mostly in [-1, 1].
///
/// `base_wavelength` (metres) is the coarsest octave; each next octave halves the
/// wavelength and multiplies the amplitude by `gain`. `footprint` is the size of one pixel
/// on the surface (metres): an octave fades out between wavelengths of 6 and 3 footprints,
/// so what is left is smooth enough at pixel scale for bilinear sampling to reproduce it.
/// The sum is normalised by the first four octaves only, so fine detail keeps its contrast
/// (what photometric matching needs) instead of being diluted by octaves that are gone.
pub fn fbm(
    seed: u64,
    x: f64,
    y: f64,
    base_wavelength: f64,
    octaves: u32,
    gain: f64,
    footprint: f64,
) -> f64 {
    fbm_faded(
        seed,
        x,
        y,
        base_wavelength,
        octaves,
        gain,
        footprint,
        (3.0, 6.0),
    )
}

/// [`fbm`] with the fade band given in footprints: an octave is gone below `fade.0`
/// footprints and whole above `fade.1`. [`fbm`] uses `(3, 6)`; the rich texture
/// ([`crate::Texture::Rich`]) keeps detail down to `(1.5, 3)`, close to the pixel scale,
/// which the 3x3 rays per pixel still average without visible aliasing.
#[allow(clippy::too_many_arguments)]
pub fn fbm_faded(
    seed: u64,
    x: f64,
    y: f64,
    base_wavelength: f64,
    octaves: u32,
    gain: f64,
    footprint: f64,
    fade: (f64, f64),
) -> f64 {
    let mut sum = 0.0;
    let norm = (0..octaves.min(4))
        .map(|k| gain.powi(k as i32))
        .sum::<f64>()
        .max(1e-12);
    let mut amp = 1.0;
    let mut wl = base_wavelength;
    for k in 0..octaves {
        let fade = smoothstep(fade.0, fade.1, wl / footprint.max(1e-9));
        if fade > 0.0 {
            let s = seed.wrapping_add(0x51_7cc1_b727_220a_u64.wrapping_mul(k as u64 + 1));
            // Rotate each octave a little so lattice axes do not line up across octaves.
            let (sn, cs) = (0.5 + k as f64).sin_cos();
            let (u, v) = (cs * x - sn * y, sn * x + cs * y);
            sum += amp * fade * (2.0 * value2(s, u / wl, v / wl) - 1.0);
        }
        amp *= gain;
        wl *= 0.5;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_continuous_and_bounded() {
        for i in 0..1000 {
            let x = i as f64 * 0.0137 - 3.0;
            let a = value2(7, x, 0.3 * x);
            let b = value2(7, x + 1e-6, 0.3 * x);
            assert!((0.0..=1.0).contains(&a));
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn fbm_drops_octaves_below_the_footprint() {
        // With a footprint larger than every wavelength, nothing is left.
        assert_eq!(fbm(1, 0.3, 0.4, 1.0, 5, 0.6, 10.0), 0.0);
        assert_ne!(fbm(1, 0.3, 0.4, 1.0, 5, 0.6, 0.001), 0.0);
    }
}
