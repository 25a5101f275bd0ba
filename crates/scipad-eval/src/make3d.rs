//! Make3D Test134 (zero-shot depth): file pairs, the `.mat` ground truth and the 2:1 crop.
//!
//! Layout (<http://make3d.cs.cornell.edu/data.html>): `Test134/img-NAME.jpg` (2272 rows ×
//! 1704 columns, portrait) and `Gridlaserdata/depth_sph_corr-NAME.mat`, a MATLAB v5 file
//! whose `Position3DGrid` is 55×305×4 doubles; channel 3 (0-based) is the depth in metres.
//! The 55 rows span the image's 2272 rows, the 305 columns its 1704 columns.
//!
//! The crop is the one in the script Clément Godard posted for Monodepth2's Make3D numbers
//! (nianticlabs/monodepth2 issue #89; mrharicot/monodepth issue #189: "centre crop to 2:1"):
//! - image: keep the central `1704 / 2 = 852` rows, `(2272 - 852) / 2 .. (2272 + 852) / 2`
//!   = rows 710..1562, all columns: a 1704×852 (2:1) picture fed to the network
//!   ([`image_crop_rows`], [`crop_image_rows`]);
//! - depth: keep the matching central 21 of 55 rows, `(55 - 21) / 2 .. (55 + 21) / 2` = rows
//!   17..38, all 305 columns ([`crop_depth`]);
//! - the prediction's depth is then resized to 21×305 with `INTER_NEAREST` and scored with
//!   `0 < gt < 70` ([`crate::protocol::Protocol::Make3d`]).
//!
//! JPEG decoding is left to the caller (the `image` crate, as scipad-data uses); this
//! module lists the pairs and reads the depth.
//!
//! The MAT reader understands level-5 files: little- or big-endian, `miCOMPRESSED`
//! (zlib) elements as MATLAB ≥ 7 writes them, numeric `miMATRIX` arrays stored in any numeric
//! type (MATLAB shrinks doubles to smaller integer types when they fit). v7.3 (HDF5) files
//! are refused with that reason.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::depth::DepthImage;
use crate::npy::NpyError;

/// Rows of the Make3D depth grid kept by the 2:1 crop.
pub const CROPPED_DEPTH_ROWS: usize = 21;

fn malformed(path: &Path, what: impl Into<String>) -> NpyError {
    NpyError::Malformed {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

/// A numeric MATLAB array: `dims` as MATLAB lists them, `data` in column-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct MatArray {
    pub dims: Vec<usize>,
    pub data: Vec<f64>,
}

impl MatArray {
    /// Element `(i, j, k)` of a 3-D array (0-based).
    pub fn at3(&self, i: usize, j: usize, k: usize) -> f64 {
        self.data[i + self.dims[0] * (j + self.dims[1] * k)]
    }
}

struct Cursor<'a> {
    b: &'a [u8],
    at: usize,
    big: bool,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or_else(|| {
                format!(
                    "truncated: needs {n} bytes at offset {}, {} left",
                    self.at,
                    self.b.len() - self.at
                )
            })?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b: [u8; 4] = self.take(4)?.try_into().unwrap();
        Ok(if self.big {
            u32::from_be_bytes(b)
        } else {
            u32::from_le_bytes(b)
        })
    }
    /// One data element: `(type, payload)`, padding skipped.
    fn element(&mut self) -> Result<(u32, &'a [u8]), String> {
        let first = self.u32()?;
        let (ty, n, small) = if first >> 16 != 0 {
            (first & 0xffff, (first >> 16) as usize, true)
        } else {
            (first, self.u32()? as usize, false)
        };
        if small {
            if n > 4 {
                return Err(format!("small data element of {n} bytes"));
            }
            let d = self.take(4)?;
            return Ok((ty, &d[..n]));
        }
        let d = self.take(n)?;
        if ty != MI_COMPRESSED {
            let pad = (8 - n % 8) % 8;
            self.at = (self.at + pad).min(self.b.len());
        }
        Ok((ty, d))
    }
}

const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_INT8: u32 = 1;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

fn numbers(ty: u32, d: &[u8], big: bool) -> Result<Vec<f64>, String> {
    macro_rules! conv {
        ($t:ty, $n:expr) => {
            d.chunks_exact($n)
                .map(|c| {
                    let b: [u8; $n] = c.try_into().unwrap();
                    (if big {
                        <$t>::from_be_bytes(b)
                    } else {
                        <$t>::from_le_bytes(b)
                    }) as f64
                })
                .collect()
        };
    }
    Ok(match ty {
        1 => d.iter().map(|&x| x as i8 as f64).collect(),
        2 => d.iter().map(|&x| x as f64).collect(),
        3 => conv!(i16, 2),
        4 => conv!(u16, 2),
        5 => conv!(i32, 4),
        6 => conv!(u32, 4),
        7 => conv!(f32, 4),
        9 => conv!(f64, 8),
        12 => conv!(i64, 8),
        13 => conv!(u64, 8),
        t => return Err(format!("data type {t} is not numeric")),
    })
}

/// Parse one `miMATRIX` payload; `Ok(None)` for a non-numeric class or another name.
fn matrix(d: &[u8], big: bool, want: &str) -> Result<Option<(String, MatArray)>, String> {
    let mut c = Cursor { b: d, at: 0, big };
    let (ty, flags) = c.element()?;
    if ty != MI_UINT32 || flags.len() < 8 {
        return Err("array flags missing".into());
    }
    let f0 = if big {
        u32::from_be_bytes(flags[..4].try_into().unwrap())
    } else {
        u32::from_le_bytes(flags[..4].try_into().unwrap())
    };
    let class = f0 & 0xff;
    let (ty, dims) = c.element()?;
    if ty != MI_INT32 {
        return Err("dimensions missing".into());
    }
    let dims: Vec<usize> = numbers(MI_INT32, dims, big)?
        .into_iter()
        .map(|v| v as usize)
        .collect();
    let (ty, name) = c.element()?;
    if ty != MI_INT8 {
        return Err("array name missing".into());
    }
    let name = String::from_utf8_lossy(name).into_owned();
    if name != want || !(6..=15).contains(&class) {
        return Ok(None);
    }
    let (ty, real) = c.element()?;
    let data = numbers(ty, real, big).map_err(|e| format!("{name}: {e}"))?;
    let n: usize = dims.iter().product();
    if data.len() != n {
        return Err(format!(
            "{name}: dimensions {dims:?} need {n} values, found {}",
            data.len()
        ));
    }
    Ok(Some((name, MatArray { dims, data })))
}

/// Read the numeric variable `name` from a MATLAB level-5 `.mat` file (real part).
pub fn read_mat_variable(path: impl AsRef<Path>, name: &str) -> Result<MatArray, NpyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| NpyError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if bytes.len() < 128 {
        return Err(malformed(
            path,
            "too short for a MAT-file header (128 bytes)",
        ));
    }
    let text = String::from_utf8_lossy(&bytes[..116]);
    if text.starts_with("MATLAB 7.3") {
        return Err(malformed(
            path,
            "MATLAB v7.3 (HDF5) files are not supported; save with -v7",
        ));
    }
    let big = match &bytes[126..128] {
        b"IM" => false,
        b"MI" => true,
        e => {
            return Err(malformed(
                path,
                format!("not a MATLAB level-5 file (endian indicator {e:?})"),
            ))
        }
    };
    let mut c = Cursor {
        b: &bytes,
        at: 128,
        big,
    };
    while c.at + 8 <= bytes.len() {
        let (ty, d) = c.element().map_err(|e| malformed(path, e))?;
        let found = match ty {
            MI_MATRIX => matrix(d, big, name),
            MI_COMPRESSED => {
                let mut out = Vec::new();
                flate2::read::ZlibDecoder::new(d)
                    .read_to_end(&mut out)
                    .map_err(|e| malformed(path, format!("bad compressed element: {e}")))?;
                let mut inner = Cursor {
                    b: &out,
                    at: 0,
                    big,
                };
                match inner.element() {
                    Ok((MI_MATRIX, m)) => matrix(m, big, name),
                    Ok(_) => Ok(None),
                    Err(e) => Err(e),
                }
            }
            _ => Ok(None),
        }
        .map_err(|e| malformed(path, e))?;
        if let Some((_, a)) = found {
            return Ok(a);
        }
    }
    Err(malformed(path, format!("no numeric variable {name:?}")))
}

/// The depth channel of `Position3DGrid` (55×305×4 → 55×305, channel 3), uncropped.
pub fn read_make3d_depth(path: impl AsRef<Path>) -> Result<DepthImage, NpyError> {
    let path = path.as_ref();
    let a = read_mat_variable(path, "Position3DGrid")?;
    let &[h, w, c] = a.dims.as_slice() else {
        return Err(malformed(
            path,
            format!("Position3DGrid is {:?}, expected 55x305x4", a.dims),
        ));
    };
    if c < 4 {
        return Err(malformed(
            path,
            format!("Position3DGrid is {h}x{w}x{c}: no depth channel (index 3)"),
        ));
    }
    let mut data = Vec::with_capacity(h * w);
    for i in 0..h {
        for j in 0..w {
            data.push(a.at3(i, j, 3) as f32);
        }
    }
    Ok(DepthImage::new(h, w, data))
}

/// The central 21 rows of a Make3D depth grid: `(h - 21) / 2 .. (h + 21) / 2` (17..38 of 55).
///
/// # Panics
/// If the map has fewer than 21 rows.
pub fn crop_depth(depth: &DepthImage) -> DepthImage {
    let (r0, r1) = depth_crop_rows(depth.height);
    DepthImage::new(
        r1 - r0,
        depth.width,
        depth.data[r0 * depth.width..r1 * depth.width].to_vec(),
    )
}

/// Rows kept of an `h`-row depth grid.
pub fn depth_crop_rows(h: usize) -> (usize, usize) {
    assert!(
        h >= CROPPED_DEPTH_ROWS,
        "a Make3D depth grid has 55 rows, got {h}"
    );
    ((h - CROPPED_DEPTH_ROWS) / 2, (h + CROPPED_DEPTH_ROWS) / 2)
}

/// Rows kept of an image `height × width` (portrait): the central `width / 2`, giving 2:1.
/// For 2272×1704: `(710, 1562)`.
pub fn image_crop_rows(height: usize, width: usize) -> (usize, usize) {
    let new_h = (width / 2).min(height);
    ((height - new_h) / 2, (height + new_h) / 2)
}

/// Crop an interleaved `height × width × channels` image to its central 2:1 rows; returns the
/// pixels and the new height.
pub fn crop_image_rows(
    pixels: &[u8],
    height: usize,
    width: usize,
    channels: usize,
) -> (Vec<u8>, usize) {
    assert_eq!(pixels.len(), height * width * channels, "image size");
    let (r0, r1) = image_crop_rows(height, width);
    let row = width * channels;
    (pixels[r0 * row..r1 * row].to_vec(), r1 - r0)
}

/// One Test134 sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Make3dPair {
    /// `NAME` of `img-NAME.jpg`.
    pub name: String,
    pub image: PathBuf,
    pub depth: PathBuf,
}

/// The Test134 pairs under `root` (`root/Test134/img-*.jpg` with
/// `root/Gridlaserdata/depth_sph_corr-*.mat`), sorted by name.
///
/// # Errors
/// A missing directory, or an image without its depth file.
pub fn list_test134(root: impl AsRef<Path>) -> Result<Vec<Make3dPair>, NpyError> {
    let root = root.as_ref();
    let dir = root.join("Test134");
    let rd = std::fs::read_dir(&dir).map_err(|source| NpyError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut pairs = Vec::new();
    for e in rd {
        let e = e.map_err(|source| NpyError::Io {
            path: dir.clone(),
            source,
        })?;
        let f = e.file_name().to_string_lossy().into_owned();
        let Some(name) = f.strip_prefix("img-").and_then(|s| s.strip_suffix(".jpg")) else {
            continue;
        };
        let depth = root
            .join("Gridlaserdata")
            .join(format!("depth_sph_corr-{name}.mat"));
        if !depth.is_file() {
            return Err(malformed(&depth, format!("missing: the depth of {f}")));
        }
        pairs.push(Make3dPair {
            name: name.to_string(),
            image: e.path(),
            depth,
        });
    }
    pairs.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(pairs)
}

/// The cropped 21×305 ground truth of every pair, in order (what
/// [`crate::protocol::Protocol::Make3d`] scores against).
pub fn load_ground_truth(pairs: &[Make3dPair]) -> Result<Vec<DepthImage>, NpyError> {
    pairs
        .iter()
        .map(|p| read_make3d_depth(&p.depth).map(|d| crop_depth(&d)))
        .collect()
}

/// An uncompressed MATLAB level-5 file holding one double array `name` of size `dims`
/// (column-major `data`, as MATLAB stores it): what `save -v6` writes. For test fixtures
/// and for users converting their own depth grids; [`read_mat_variable`] reads it back.
///
/// # Panics
/// When `data.len()` is not the product of `dims`.
pub fn write_mat_v5(name: &str, dims: &[i32], data: &[f64]) -> Vec<u8> {
    assert_eq!(
        data.len() as i64,
        dims.iter().map(|&d| i64::from(d)).product::<i64>(),
        "MAT array {name}: {} values for dims {dims:?}",
        data.len()
    );
    // One tagged element, padded to 8 bytes.
    fn element(ty: u32, payload: &[u8]) -> Vec<u8> {
        let mut v = ty.to_le_bytes().to_vec();
        v.extend((payload.len() as u32).to_le_bytes());
        v.extend(payload);
        v.resize(v.len().next_multiple_of(8), 0);
        v
    }
    const MI_INT8: u32 = 1;
    const MI_INT32: u32 = 5;
    const MI_UINT32: u32 = 6;
    const MI_DOUBLE: u32 = 9;
    const MI_MATRIX: u32 = 14;
    const MX_DOUBLE_CLASS: u8 = 6;
    let mut body = element(MI_UINT32, &[MX_DOUBLE_CLASS, 0, 0, 0, 0, 0, 0, 0]);
    let dims: Vec<u8> = dims.iter().flat_map(|d| d.to_le_bytes()).collect();
    body.extend(element(MI_INT32, &dims));
    body.extend(element(MI_INT8, name.as_bytes()));
    let values: Vec<u8> = data.iter().flat_map(|d| d.to_le_bytes()).collect();
    body.extend(element(MI_DOUBLE, &values));
    let mut file = format!("{:<116}", "MATLAB 5.0 MAT-file, written by scipad").into_bytes();
    file.extend([0u8; 8]); // subsystem data offset
    file.extend(0x0100u16.to_le_bytes()); // version
    file.extend(b"IM"); // little-endian
    file.extend(element(MI_MATRIX, &body));
    file
}
