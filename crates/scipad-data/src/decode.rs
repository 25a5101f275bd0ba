//! PNG / JPEG bytes -> an 8-bit RGB image, the first step of the frame pipeline.
//!
//! Users convert KITTI's PNGs to JPEG to save disk (Monodepth2's `--png` flag exists for
//! this reason), so both formats are accepted and told apart by their magic bytes, not by
//! the file extension. Every input ends up as RGB, as Monodepth2's
//! `pil.open(path).convert('RGB')` does:
//!
//! - grey (`L`) -> `R = G = B = L`;
//! - grey + alpha, RGBA -> the alpha channel is dropped (not composited), which is what
//!   Pillow's `LA -> RGB` and `RGBA -> RGB` conversions do;
//! - 16-bit PNGs are reduced to their high byte (Pillow opens 16-bit RGB PNGs as 8-bit RGB
//!   the same way);
//! - palette PNGs are expanded to RGB(A).
//!
//! Truncated or corrupt data is a [`DataError::Image`] naming the file, never a silently
//! grey bottom half (Pillow also refuses truncated files unless `LOAD_TRUNCATED_IMAGES` is
//! set): a JPEG must end its last scan with an end-of-image marker, and the JPEG decoder
//! runs in strict mode; the PNG decoder checks chunk CRCs and the zlib stream.
//!
//! # Layout
//! [`Rgb8Image::data`] is row-major HWC: the byte of channel `c` of the pixel in column
//! `x` and row `y` is at `(y * width + x) * 3 + c`; row 0 is the top of the picture.

use std::io::Cursor;
use std::path::Path;

use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

use crate::error::{DataError, Result};

/// An 8-bit RGB image, row-major HWC (see the module docs for the exact layout).
#[derive(Clone, PartialEq, Eq)]
pub struct Rgb8Image {
    pub width: u32,
    pub height: u32,
    /// `height * width * 3` bytes, row-major, channels interleaved (R, G, B).
    pub data: Vec<u8>,
}

impl std::fmt::Debug for Rgb8Image {
    // The pixel buffer is far too long to print; show the size only.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Rgb8Image({}x{} RGB8, {} bytes)",
            self.width,
            self.height,
            self.data.len()
        )
    }
}

impl Rgb8Image {
    /// Wraps an HWC RGB8 buffer, checking that its length is `width * height * 3`.
    pub fn from_raw(width: u32, height: u32, data: Vec<u8>) -> Result<Self> {
        let expected = width as usize * height as usize * 3;
        if data.len() != expected {
            return Err(DataError::Invalid(format!(
                "RGB8 buffer of {width}x{height} needs {expected} bytes, got {}",
                data.len()
            )));
        }
        Ok(Rgb8Image {
            width,
            height,
            data,
        })
    }

    /// An image filled with one colour.
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> Self {
        let n = width as usize * height as usize;
        let mut data = Vec::with_capacity(n * 3);
        for _ in 0..n {
            data.extend_from_slice(&rgb);
        }
        Rgb8Image {
            width,
            height,
            data,
        }
    }

    /// The pixel in column `x`, row `y` (row 0 = top). Panics when out of range, like
    /// slice indexing: callers index with loop bounds taken from the image itself.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// The same image mirrored left-right: column `x` becomes column `width - 1 - x`
    /// (what `PIL.Image.transpose(FLIP_LEFT_RIGHT)` does).
    pub fn flipped_horizontally(&self) -> Rgb8Image {
        let w = self.width as usize;
        let mut data = vec![0u8; self.data.len()];
        for (src_row, dst_row) in self
            .data
            .chunks_exact(w * 3)
            .zip(data.chunks_exact_mut(w * 3))
        {
            for (x, px) in src_row.chunks_exact(3).enumerate() {
                let d = (w - 1 - x) * 3;
                dst_row[d..d + 3].copy_from_slice(px);
            }
        }
        Rgb8Image {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// Which decoder a byte string needs, from its magic bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg,
}

const PNG_MAGIC: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// The format of `bytes` from its signature (PNG: the 8-byte signature; JPEG: the SOI
/// marker `FF D8 FF`), or `None` for anything else.
pub fn sniff_format(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(&PNG_MAGIC) {
        Some(ImageFormat::Png)
    } else if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else {
        None
    }
}

/// The most a decoder may allocate for one decoded image (256 MiB: a 4K RGBA frame is 33 MB,
/// a KITTI frame 1.4 MB). A header is read before any pixel buffer is allocated, so a file of a
/// few bytes claiming 160 x 150 million pixels is an error naming its size, not a 72 GB
/// allocation (found by fuzzing).
pub const MAX_DECODED_BYTES: usize = 256 << 20;

/// Refuses a decoded size above [`MAX_DECODED_BYTES`], naming the dimensions.
pub(crate) fn check_decoded_size(
    name: &Path,
    format: &str,
    width: usize,
    height: usize,
    bytes: usize,
) -> Result<()> {
    if bytes > MAX_DECODED_BYTES {
        return Err(DataError::image(
            name,
            format!(
                "{format}: the header says {width}x{height} pixels ({} MiB decoded), more than \
                 the {} MiB a frame may take",
                bytes >> 20,
                MAX_DECODED_BYTES >> 20
            ),
        ));
    }
    Ok(())
}

/// Decodes PNG or JPEG `bytes` to RGB8. `name` is the file (or object key) the bytes came
/// from; it is only used in error messages.
pub fn decode_rgb8(bytes: &[u8], name: &Path) -> Result<Rgb8Image> {
    match sniff_format(bytes) {
        Some(ImageFormat::Png) => decode_png(bytes, name),
        Some(ImageFormat::Jpeg) => decode_jpeg(bytes, name),
        None => Err(DataError::image(
            name,
            format!(
                "not a PNG or JPEG file (starts with {:02X?})",
                &bytes[..bytes.len().min(8)]
            ),
        )),
    }
}

/// Reads and decodes one image file.
pub fn decode_file(path: &Path) -> Result<Rgb8Image> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_rgb8(&bytes, path)
}

fn decode_png(bytes: &[u8], name: &Path) -> Result<Rgb8Image> {
    let err = |e: png::DecodingError| DataError::image(name, format!("PNG: {e}"));
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    // Palette -> RGB(A), grey < 8 bit -> 8 bit, tRNS -> alpha, 16 bit -> 8 bit.
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(err)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| DataError::image(name, "PNG: image too large"))?;
    let (w, h) = (reader.info().width as usize, reader.info().height as usize);
    check_decoded_size(name, "PNG", w, h, size)?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(err)?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width, info.height);
    let n = w as usize * h as usize;
    let data = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => strip_alpha::<4>(&buf, n),
        png::ColorType::Grayscale => grey_to_rgb(&buf, n, 1),
        png::ColorType::GrayscaleAlpha => grey_to_rgb(&buf, n, 2),
        png::ColorType::Indexed => {
            // normalize_to_color8 expands palettes; reaching here means it did not.
            return Err(DataError::image(
                name,
                "PNG: palette image was not expanded",
            ));
        }
    };
    if data.len() != n * 3 || info.bit_depth != png::BitDepth::Eight {
        return Err(DataError::image(
            name,
            format!(
                "PNG: unexpected decoded layout {:?}/{:?}",
                info.color_type, info.bit_depth
            ),
        ));
    }
    Ok(Rgb8Image {
        width: w,
        height: h,
        data,
    })
}

/// `true` when an end-of-image marker (`FF D9`) follows the last start-of-scan marker
/// (`FF DA`). Entropy-coded data cannot contain `FF D9` (an `FF` data byte is stuffed as
/// `FF 00`), and an EXIF thumbnail's own EOI comes before the main scan, so a file cut
/// anywhere after its header fails this check.
fn jpeg_has_final_eoi(bytes: &[u8]) -> bool {
    let last = |marker: u8| {
        bytes
            .windows(2)
            .rposition(|w| w[0] == 0xFF && w[1] == marker)
    };
    match (last(0xDA), last(0xD9)) {
        (Some(sos), Some(eoi)) => eoi > sos,
        _ => false,
    }
}

fn decode_jpeg(bytes: &[u8], name: &Path) -> Result<Rgb8Image> {
    // zune-jpeg pads a cut-off scan with grey even in strict mode; refuse it up front.
    if !jpeg_has_final_eoi(bytes) {
        return Err(DataError::image(
            name,
            format!(
                "JPEG: truncated ({} bytes, no end-of-image marker after the last scan)",
                bytes.len()
            ),
        ));
    }
    // Strict mode: corrupt entropy-coded data is an error.
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder
        .decode_headers()
        .map_err(|e| DataError::image(name, format!("JPEG: {e:?}")))?;
    if let Some(info) = decoder.info() {
        let (w, h) = (usize::from(info.width), usize::from(info.height));
        check_decoded_size(name, "JPEG", w, h, w * h * 3)?;
    }
    let pixels = decoder
        .decode()
        .map_err(|e| DataError::image(name, format!("JPEG: {e:?}")))?;
    let info = decoder
        .info()
        .ok_or_else(|| DataError::image(name, "JPEG: no header after decoding"))?;
    let (w, h) = (usize::from(info.width), usize::from(info.height));
    let n = w * h;
    let data = match decoder.output_colorspace() {
        Some(ColorSpace::RGB) if pixels.len() == n * 3 => pixels,
        Some(ColorSpace::Luma) if pixels.len() == n => grey_to_rgb(&pixels, n, 1),
        other => {
            return Err(DataError::image(
                name,
                format!(
                    "JPEG: unsupported output colour space {other:?} ({} bytes)",
                    pixels.len()
                ),
            ))
        }
    };
    Ok(Rgb8Image {
        width: w as u32,
        height: h as u32,
        data,
    })
}

/// RGBA (N = 4) -> RGB by dropping the alpha byte.
fn strip_alpha<const N: usize>(src: &[u8], n: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(n * 3);
    for px in src.chunks_exact(N) {
        out.extend_from_slice(&px[..3]);
    }
    out
}

/// Grey (stride 1) or grey + alpha (stride 2) -> RGB with R = G = B = grey.
fn grey_to_rgb(src: &[u8], n: usize, stride: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(n * 3);
    for px in src.chunks_exact(stride) {
        out.extend_from_slice(&[px[0], px[0], px[0]]);
    }
    out
}
