//! Per-pixel semantic labels of a frame, for TriDepth's triplet loss (issue 14).
//!
//! Label maps are 8-bit single-channel PNGs of class ids (greyscale, or a palette PNG whose
//! indices are the ids, as Cityscapes-style tools write them), one per frame, in the KITTI
//! Raw layout beside the frames:
//! ```text
//! <date>/<drive>_sync/image_02/data/0000000069.png       the frame
//! <date>/<drive>_sync/semantic/image_02/0000000069.png   its labels
//! ```
//! scipad-synth writes them for the synthetic set; for KITTI the user puts their
//! segmentation there. Only equality of ids matters to the loss.
//!
//! A label map must have its frame's size. It is resized to the training size with
//! nearest-neighbour sampling at pixel centres (Pillow's `NEAREST`: source pixel
//! `floor((x + 0.5) · W_in / W_out)`), since interpolating ids would invent classes, and
//! flipped with the frame.

use std::io::Cursor;
use std::path::Path;

use crate::error::{DataError, Result};

/// Class ids of one frame, row-major.
#[derive(Clone, PartialEq, Eq)]
pub struct LabelMap {
    pub width: u32,
    pub height: u32,
    /// `height * width` ids.
    pub data: Vec<u8>,
}

impl std::fmt::Debug for LabelMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LabelMap({}x{})", self.width, self.height)
    }
}

impl LabelMap {
    /// Nearest-neighbour resize at pixel centres (see the module docs).
    pub fn resized_nearest(&self, width: u32, height: u32) -> LabelMap {
        if (width, height) == (self.width, self.height) {
            return self.clone();
        }
        let source = |x: u32, n_out: u32, n_in: u32| -> usize {
            let s = ((x as u64 * 2 + 1) * n_in as u64) / (2 * n_out as u64);
            s.min(n_in as u64 - 1) as usize
        };
        let cols: Vec<usize> = (0..width).map(|x| source(x, width, self.width)).collect();
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            let row = source(y, height, self.height) * self.width as usize;
            data.extend(cols.iter().map(|&c| self.data[row + c]));
        }
        LabelMap {
            width,
            height,
            data,
        }
    }

    /// The map mirrored left to right (column `x` → `W − 1 − x`), as frames are flipped.
    pub fn flipped_horizontally(&self) -> LabelMap {
        let mut data = self.data.clone();
        for row in data.chunks_exact_mut(self.width as usize) {
            row.reverse();
        }
        LabelMap {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// The label map's key for a KITTI Raw frame key (`<drive>/image_0X/data/<name>.<ext>` →
/// `<drive>/semantic/image_0X/<name>.png`); `None` for a key of another layout.
pub fn label_key(frame_key: &str) -> Option<String> {
    let (dir, file) = frame_key.rsplit_once('/')?;
    let dir = dir.strip_suffix("/data")?;
    let (drive, camera) = dir.rsplit_once('/')?;
    if !camera.starts_with("image_0") {
        return None;
    }
    let stem = file.rsplit_once('.').map_or(file, |(s, _)| s);
    Some(format!("{drive}/semantic/{camera}/{stem}.png"))
}

/// Decodes a label PNG (8-bit greyscale, or 8-bit palette: the indices are the ids).
///
/// # Errors
/// [`DataError::Image`] naming `name`: not a PNG, truncated, or not 8-bit single-channel.
pub fn decode_label_png(bytes: &[u8], name: &Path) -> Result<LabelMap> {
    let err = |m: String| DataError::image(name, format!("label PNG: {m}"));
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    // No transformations: a palette must stay indices, not become colours.
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(|e| err(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| err("image too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(e.to_string()))?;
    buf.truncate(info.buffer_size());
    let single = matches!(
        info.color_type,
        png::ColorType::Grayscale | png::ColorType::Indexed
    );
    if !single || info.bit_depth != png::BitDepth::Eight {
        return Err(err(format!(
            "{:?} {:?}; class ids need an 8-bit greyscale or palette PNG",
            info.color_type, info.bit_depth
        )));
    }
    if buf.len() != info.width as usize * info.height as usize {
        return Err(err(format!(
            "{} bytes for {}x{}",
            buf.len(),
            info.width,
            info.height
        )));
    }
    Ok(LabelMap {
        width: info.width,
        height: info.height,
        data: buf,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(color: png::ColorType, depth: png::BitDepth, w: u32, h: u32, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, w, h);
            e.set_color(color);
            e.set_depth(depth);
            if color == png::ColorType::Indexed {
                e.set_palette(vec![0u8; 3 * 256]);
            }
            e.write_header().unwrap().write_image_data(data).unwrap();
        }
        out
    }

    #[test]
    fn the_label_key_sits_beside_the_frame() {
        assert_eq!(
            label_key("2011_09_26/2011_09_26_drive_0002_sync/image_03/data/0000000069.jpg")
                .as_deref(),
            Some("2011_09_26/2011_09_26_drive_0002_sync/semantic/image_03/0000000069.png")
        );
        assert_eq!(label_key("sequences/08/image_2/000001.png"), None);
        assert_eq!(label_key("own/0001.png"), None);
    }

    #[test]
    fn greyscale_and_palette_pngs_give_their_ids_and_rgb_is_refused() {
        let ids = [0u8, 1, 2, 6, 6, 3];
        let grey = png(png::ColorType::Grayscale, png::BitDepth::Eight, 3, 2, &ids);
        let m = decode_label_png(&grey, Path::new("g.png")).unwrap();
        assert_eq!((m.width, m.height, m.data.as_slice()), (3, 2, &ids[..]));
        let pal = png(png::ColorType::Indexed, png::BitDepth::Eight, 3, 2, &ids);
        assert_eq!(
            decode_label_png(&pal, Path::new("p.png")).unwrap().data,
            ids
        );
        let rgb = png(png::ColorType::Rgb, png::BitDepth::Eight, 1, 2, &[0; 6]);
        let e = decode_label_png(&rgb, Path::new("x/rgb.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x/rgb.png") && e.contains("Rgb"), "{e}");
        let e = decode_label_png(&grey[..grey.len() - 20], Path::new("cut.png"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut.png"), "{e}");
    }

    #[test]
    fn nearest_resize_samples_pixel_centres_like_pillow() {
        // 4 columns to 2: Pillow's NEAREST takes columns 1 and 3 (centres 0.5·2 = 1, 1.5·2 = 3).
        let m = LabelMap {
            width: 4,
            height: 1,
            data: vec![10, 11, 12, 13],
        };
        assert_eq!(m.resized_nearest(2, 1).data, vec![11, 13]);
        // 2 columns to 5: floor((x + 0.5) · 2 / 5) = 0, 0, 1, 1, 1.
        let m = LabelMap {
            width: 2,
            height: 1,
            data: vec![1, 2],
        };
        assert_eq!(m.resized_nearest(5, 1).data, vec![1, 1, 2, 2, 2]);
        let f = LabelMap {
            width: 3,
            height: 2,
            data: vec![1, 2, 3, 4, 5, 6],
        }
        .flipped_horizontally();
        assert_eq!(f.data, vec![3, 2, 1, 6, 5, 4]);
    }
}
