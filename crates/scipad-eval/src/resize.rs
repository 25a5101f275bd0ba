//! `cv2.resize` on single-channel `float32` images, reproduced operation for operation.
//!
//! Monodepth2 resizes each predicted disparity to its ground-truth size with
//! `cv2.resize(disp, (w, h))`, i.e. `INTER_LINEAR`. For `CV_32F` OpenCV takes the generic
//! separable path of `modules/imgproc/src/resize.cpp` (`resizeGeneric_` with
//! `HResizeLinear` / `VResizeLinear`); the fixed-point coefficients (`INTER_RESIZE_COEF_SCALE`)
//! are used for `CV_8U` only, so float images get float coefficients:
//!
//! - `scale = 1 / (dst / src)` in `f64` (OpenCV inverts the inverse scale);
//! - per output column `fx = (float)((dx + 0.5) * scale - 0.5)`, `sx = floor(fx)`,
//!   `fx -= sx` (in `f32`); `sx < 0` gives `fx = 0, sx = 0`; `sx >= src_w - 1` gives
//!   `fx = 0, sx = src_w - 1` (edges clamped); weights `1 - fx` and `fx`;
//! - per output row the same `fy`, `sy`, **without** the reset: the two source rows `sy`,
//!   `sy + 1` are clamped to `[0, src_h - 1]` (`BORDER_REPLICATE`) and keep weights
//!   `1 - fy`, `fy`;
//! - each source row is first resized horizontally, `h = S[sx]·(1-fx) + S[sx+1]·fx`, then the
//!   two rows are blended, `h0·(1-fy) + h1·fy`, all in `f32`.
//!
//! Equal sizes copy the image, as OpenCV does.
//!
//! Against `cv2.resize` with `cv2.ipp.setUseIPP(False)` (opencv-python-headless 5.1) this is
//! bit-identical except for exact 2× downscales, which OpenCV routes to `INTER_AREA` (same
//! value, other summation order: ≤ 1.2e-7 relative). The x86 wheels are built with Intel
//! IPP, and with IPP on (their default) images of two or more rows go through IPP's resize,
//! whose coefficients differ: up to ~7e-4 relative per pixel, ~3e-5 relative on the Eigen
//! metrics. That path is build- and CPU-dependent and is not reproduced. `INTER_NEAREST` (Godard's Make3D script)
//! takes `sx = min(floor(dx · scale), src_w - 1)`, no half-pixel shift.

/// The per-axis tables of OpenCV's linear resize for one source/destination size.
#[derive(Debug, Clone)]
pub struct LinearResizer {
    pub src_h: usize,
    pub src_w: usize,
    pub dst_h: usize,
    pub dst_w: usize,
    xofs: Vec<usize>,
    alpha: Vec<[f32; 2]>,
    yofs: Vec<[usize; 2]>,
    beta: Vec<[f32; 2]>,
}

fn axis_scale(src: usize, dst: usize) -> f64 {
    let inv_scale = dst as f64 / src as f64;
    1.0 / inv_scale
}

impl LinearResizer {
    /// Tables for `src_h × src_w → dst_h × dst_w` (all > 0).
    pub fn new(src_h: usize, src_w: usize, dst_h: usize, dst_w: usize) -> Self {
        assert!(
            src_h > 0 && src_w > 0 && dst_h > 0 && dst_w > 0,
            "empty resize"
        );
        let scale_x = axis_scale(src_w, dst_w);
        let scale_y = axis_scale(src_h, dst_h);
        let mut xofs = Vec::with_capacity(dst_w);
        let mut alpha = Vec::with_capacity(dst_w);
        for dx in 0..dst_w {
            let mut fx = ((dx as f64 + 0.5) * scale_x - 0.5) as f32;
            let mut sx = fx.floor() as i64;
            fx -= sx as f32;
            if sx < 0 {
                fx = 0.0;
                sx = 0;
            }
            if sx >= src_w as i64 - 1 {
                fx = 0.0;
                sx = src_w as i64 - 1;
            }
            xofs.push(sx as usize);
            alpha.push([1.0 - fx, fx]);
        }
        let mut yofs = Vec::with_capacity(dst_h);
        let mut beta = Vec::with_capacity(dst_h);
        let last = src_h as i64 - 1;
        for dy in 0..dst_h {
            let mut fy = ((dy as f64 + 0.5) * scale_y - 0.5) as f32;
            let sy = fy.floor() as i64;
            fy -= sy as f32;
            yofs.push([sy.clamp(0, last) as usize, (sy + 1).clamp(0, last) as usize]);
            beta.push([1.0 - fy, fy]);
        }
        LinearResizer {
            src_h,
            src_w,
            dst_h,
            dst_w,
            xofs,
            alpha,
            yofs,
            beta,
        }
    }

    fn identity(&self) -> bool {
        self.src_h == self.dst_h && self.src_w == self.dst_w
    }

    /// One source row resized horizontally (`dst_w` values).
    fn hrow(&self, row: &[f32], out: &mut [f32]) {
        let w = self.src_w;
        for dx in 0..self.dst_w {
            let sx = self.xofs[dx];
            let [a0, a1] = self.alpha[dx];
            out[dx] = if sx + 1 < w {
                row[sx] * a0 + row[sx + 1] * a1
            } else {
                row[sx] * a0
            };
        }
    }

    /// Every source row resized horizontally: `src_h × dst_w`, row-major.
    pub fn horizontal(&self, src: &[f32]) -> Vec<f32> {
        assert_eq!(src.len(), self.src_h * self.src_w, "source size");
        let mut out = vec![0f32; self.src_h * self.dst_w];
        for (row, o) in src
            .chunks_exact(self.src_w)
            .zip(out.chunks_exact_mut(self.dst_w))
        {
            self.hrow(row, o);
        }
        out
    }

    /// One output pixel from the horizontally resized rows ([`Self::horizontal`]); equal to
    /// the same pixel of [`Self::resize`] bit for bit.
    #[inline]
    pub fn sample(&self, hrows: &[f32], dy: usize, dx: usize) -> f32 {
        let [r0, r1] = self.yofs[dy];
        let [b0, b1] = self.beta[dy];
        hrows[r0 * self.dst_w + dx] * b0 + hrows[r1 * self.dst_w + dx] * b1
    }

    /// The whole resized image, `dst_h × dst_w`, row-major.
    pub fn resize(&self, src: &[f32]) -> Vec<f32> {
        assert_eq!(src.len(), self.src_h * self.src_w, "source size");
        if self.identity() {
            return src.to_vec();
        }
        let hrows = self.horizontal(src);
        let mut out = vec![0f32; self.dst_h * self.dst_w];
        for (dy, o) in out.chunks_exact_mut(self.dst_w).enumerate() {
            let [r0, r1] = self.yofs[dy];
            let [b0, b1] = self.beta[dy];
            let h0 = &hrows[r0 * self.dst_w..(r0 + 1) * self.dst_w];
            let h1 = &hrows[r1 * self.dst_w..(r1 + 1) * self.dst_w];
            for ((o, &a), &b) in o.iter_mut().zip(h0).zip(h1) {
                *o = a * b0 + b * b1;
            }
        }
        out
    }

    /// Whether the resize is the identity (OpenCV copies then).
    pub fn is_identity(&self) -> bool {
        self.identity()
    }
}

/// `cv2.resize(src, (dst_w, dst_h))` (`INTER_LINEAR`) of a row-major `src_h × src_w` image.
pub fn resize_linear(
    src: &[f32],
    src_h: usize,
    src_w: usize,
    dst_h: usize,
    dst_w: usize,
) -> Vec<f32> {
    LinearResizer::new(src_h, src_w, dst_h, dst_w).resize(src)
}

/// `cv2.resize(src, (dst_w, dst_h), interpolation=cv2.INTER_NEAREST)`.
pub fn resize_nearest(
    src: &[f32],
    src_h: usize,
    src_w: usize,
    dst_h: usize,
    dst_w: usize,
) -> Vec<f32> {
    assert_eq!(src.len(), src_h * src_w, "source size");
    assert!(dst_h > 0 && dst_w > 0, "empty resize");
    let (ifx, ify) = (axis_scale(src_w, dst_w), axis_scale(src_h, dst_h));
    let xs: Vec<usize> = (0..dst_w)
        .map(|x| ((x as f64 * ifx).floor() as usize).min(src_w - 1))
        .collect();
    let mut out = Vec::with_capacity(dst_h * dst_w);
    for y in 0..dst_h {
        let sy = ((y as f64 * ify).floor() as usize).min(src_h - 1);
        let row = &src[sy * src_w..(sy + 1) * src_w];
        out.extend(xs.iter().map(|&sx| row[sx]));
    }
    out
}
