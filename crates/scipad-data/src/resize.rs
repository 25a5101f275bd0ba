//! Resizing to the training resolution with the Lanczos filter Monodepth2 gets from Pillow.
//!
//! Monodepth2 resizes every frame with `Image.resize((W, H), Image.LANCZOS)`. Pillow's
//! algorithm (libImaging/Resample.c), which we reproduce through `fast_image_resize`'s
//! `Convolution(Lanczos3)` (a port designed to match Pillow):
//!
//! - separable: one 1-D pass per axis;
//! - kernel `lanczos3(x) = sinc(x) * sinc(x / 3)` for `|x| < 3`, else 0, with
//!   `sinc(x) = sin(pi x) / (pi x)`;
//! - pixel centres at `i + 0.5`: output pixel `i` is centred on the input coordinate
//!   `c = (i + 0.5) * scale` with `scale = in_size / out_size`;
//! - antialiased: when downsampling (`scale > 1`) the kernel is stretched by `scale`,
//!   so it covers `c ± 3 * scale` input pixels and input pixel `j` gets the weight
//!   `lanczos3((j + 0.5 - c) / scale)`; when upsampling the kernel keeps its width;
//! - the weights of one output pixel are normalised to sum to 1, then applied in fixed
//!   point to 8-bit values, with the result rounded and clipped to 0..=255 after each pass.
//!
//! Pillow runs the horizontal pass first and keeps an 8-bit (rounded, clipped)
//! intermediate; we run the two passes as two single-axis `fast_image_resize` calls in the
//! same order, because the order matters where Lanczos ringing is clipped. The fixed-point
//! precisions differ (Pillow 22 bits, `fast_image_resize` up to 15), so single values can
//! still differ by one grey level. `tests/pipeline_resize.rs` checks the result against an independent f64
//! implementation of Pillow's algorithm within that one level.

use fast_image_resize::images::{Image, ImageRef};
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions};

use crate::decode::Rgb8Image;
use crate::error::{DataError, Result};

/// A reusable Lanczos-3 resizer. It keeps its scratch buffers between calls, so one per
/// loader thread avoids an allocation per frame.
pub struct LanczosResizer {
    inner: fast_image_resize::Resizer,
    options: ResizeOptions,
}

impl Default for LanczosResizer {
    fn default() -> Self {
        Self::new()
    }
}

impl LanczosResizer {
    pub fn new() -> Self {
        LanczosResizer {
            inner: fast_image_resize::Resizer::new(),
            options: ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Lanczos3)),
        }
    }

    /// `src` resized to `width x height` (Pillow's `resize((width, height), LANCZOS)`).
    /// The same size returns a copy, as Pillow does.
    pub fn resize(&mut self, src: &Rgb8Image, width: u32, height: u32) -> Result<Rgb8Image> {
        if width == 0 || height == 0 || src.width == 0 || src.height == 0 {
            return Err(DataError::Invalid(format!(
                "cannot resize a {}x{} image to {width}x{height}",
                src.width, src.height
            )));
        }
        if (src.width, src.height) == (width, height) {
            return Ok(src.clone());
        }
        // Horizontal pass first, then vertical, each to an 8-bit image, as Pillow does.
        // (fast_image_resize alone would run the vertical pass first for u8 images; with
        // the lobes of Lanczos clipped at 0 and 255 in between, the order changes results
        // by up to ~28 levels on high-contrast edges.)
        let wide = if width != src.width {
            self.pass(src, width, src.height)?
        } else {
            src.clone()
        };
        if height != src.height {
            self.pass(&wide, width, height)
        } else {
            Ok(wide)
        }
    }

    /// One fast_image_resize call (a single-axis resize when only one size changes).
    fn pass(&mut self, src: &Rgb8Image, width: u32, height: u32) -> Result<Rgb8Image> {
        let src_view = ImageRef::new(src.width, src.height, &src.data, PixelType::U8x3)
            .map_err(|e| DataError::Invalid(format!("resize source: {e}")))?;
        let mut dst = Image::new(width, height, PixelType::U8x3);
        self.inner
            .resize(&src_view, &mut dst, &self.options)
            .map_err(|e| DataError::Invalid(format!("resize: {e}")))?;
        Rgb8Image::from_raw(width, height, dst.into_vec())
    }
}

/// One-off convenience: `src` resized with a fresh [`LanczosResizer`].
pub fn resize_lanczos3(src: &Rgb8Image, width: u32, height: u32) -> Result<Rgb8Image> {
    LanczosResizer::new().resize(src, width, height)
}
