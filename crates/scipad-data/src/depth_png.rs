//! KITTI's improved ground truth (Uhrig et al.), `proj_depth/groundtruth/image_02/%010d.png`:
//! a 16-bit greyscale PNG where `depth = value / 256` metres and `0` means "no measurement".
//!
//! Reading matches Monodepth2 (`np.array(pil.open(p)).astype(np.float32) / 256`); writing
//! matches KITTI's devkit (`uint16(D * 256)`: round half away from zero, saturate at 65535).

use std::io::Cursor;
use std::path::Path;

use crate::error::{DataError, Result};
use crate::velodyne::DepthMap;

/// Decodes the bytes of a depth PNG (`path` is used in errors only). The PNG must be 16-bit
/// greyscale, as KITTI's are.
pub fn decode_depth_png(path: impl AsRef<Path>, bytes: &[u8]) -> Result<DepthMap> {
    let path = path.as_ref();
    let bad = |e: png::DecodingError| DataError::image(path, e.to_string());
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(bad)?;
    let info = reader.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(DataError::image(
            path,
            format!(
                "expected a 16-bit greyscale depth PNG, found {:?} {:?}",
                info.color_type, info.bit_depth
            ),
        ));
    }
    let (width, height) = (info.width as usize, info.height as usize);
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| DataError::image(path, "image too large".to_string()))?;
    // The metres as f32 take twice the 16-bit samples.
    let decoded = size.max(width.saturating_mul(height).saturating_mul(4));
    crate::decode::check_decoded_size(path, "depth PNG", width, height, decoded)?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(bad)?;
    let stride = frame.line_size;
    let mut data = Vec::with_capacity(width * height);
    for row in 0..height {
        let line = &buf[row * stride..row * stride + 2 * width];
        // PNG stores 16-bit samples big-endian.
        data.extend(
            line.chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 / 256.0),
        );
    }
    Ok(DepthMap {
        width,
        height,
        data,
    })
}

/// Reads a depth PNG from disk.
pub fn read_depth_png(path: impl AsRef<Path>) -> Result<DepthMap> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_depth_png(path, &bytes)
}

/// Depth (metres) to KITTI's uint16 code: `round(d * 256)` half away from zero, saturated to
/// `0..=65535`; non-positive and non-finite depths give 0 (invalid). Depths below 1/512 m also
/// become 0, as in KITTI's devkit.
#[allow(clippy::neg_cmp_op_on_partial_ord)] // `!(d > 0.0)` is deliberately true for NaN
pub fn depth_to_u16(d: f32) -> u16 {
    if !(d > 0.0) {
        return 0;
    }
    let v = (d as f64 * 256.0).round();
    if v >= 65535.0 {
        65535
    } else {
        v as u16
    }
}

/// Encodes a depth map as KITTI's 16-bit PNG (see [`depth_to_u16`]).
pub fn encode_depth_png(map: &DepthMap) -> Result<Vec<u8>> {
    if map.data.len() != map.width * map.height {
        return Err(DataError::Invalid(format!(
            "depth map of {}x{} has {} values",
            map.width,
            map.height,
            map.data.len()
        )));
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, map.width as u32, map.height as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Sixteen);
        let err = |e: png::EncodingError| DataError::Invalid(format!("PNG encoding failed: {e}"));
        let mut writer = enc.write_header().map_err(err)?;
        let mut raw = Vec::with_capacity(map.data.len() * 2);
        for &d in &map.data {
            raw.extend_from_slice(&depth_to_u16(d).to_be_bytes());
        }
        writer.write_image_data(&raw).map_err(err)?;
        writer.finish().map_err(err)?;
    }
    Ok(out)
}

/// Writes a depth map as KITTI's 16-bit PNG.
pub fn write_depth_png(path: impl AsRef<Path>, map: &DepthMap) -> Result<()> {
    let path = path.as_ref();
    let bytes = encode_depth_png(map)?;
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}
