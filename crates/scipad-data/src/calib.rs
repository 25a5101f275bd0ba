//! KITTI calibration files: `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` of KITTI Raw
//! (one pair per date folder) and `calib.txt` of KITTI Odometry (one per sequence).
//!
//! All three share one text format: lines `KEY: v v v ...`. Some values are not numbers
//! (`calib_time: 09-Jan-2012 13:57:47`); they are kept as text and only fail when a caller
//! asks for them as numbers. Matrices are stored row-major, as KITTI writes them.
//!
//! Conventions:
//! - `P_rect_0x` (3x4) projects points in the *rectified camera-0 frame* to pixels of camera
//!   x; its left 3x3 block is the rectified intrinsic matrix of camera x.
//! - `R_rect_00` (3x3) rotates camera-0 coordinates into the rectified camera-0 frame.
//! - `R`, `T` of `calib_velo_to_cam.txt` map Velodyne coordinates to (unrectified) camera 0.
//! - `S_rect_0x` is the rectified image size as `width height` (KITTI order).
//!
//! Errors: a key that is absent gives [`DataError::MissingKey`] naming file and key; a value
//! that does not parse, or has the wrong number of entries, gives [`DataError::Parse`] with
//! the 1-based line.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// 3x3 row-major matrix (`m[row][col]`).
pub type Mat3 = [[f64; 3]; 3];
/// 3x4 row-major matrix (`m[row][col]`).
pub type Mat34 = [[f64; 4]; 3];
/// 4x4 row-major matrix (`m[row][col]`), a rigid transform in homogeneous coordinates.
pub type Mat4 = [[f64; 4]; 4];

/// 4x4 identity.
pub const IDENTITY4: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// One parsed `KEY: values` file. Keeps the raw text of each value and its line number so
/// that a bad number can be reported where it is.
#[derive(Debug, Clone)]
pub struct CalibFile {
    path: PathBuf,
    /// (key, value text, 1-based line), in file order.
    entries: Vec<(String, String, usize)>,
}

impl CalibFile {
    /// Reads and splits a calibration file from disk.
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        Self::parse(path, &text)
    }

    /// Splits `text` (the content of `path`; the path is only used in errors).
    /// Blank lines are skipped; any other line without a `:` is a parse error.
    pub fn parse(path: impl AsRef<Path>, text: &str) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let mut entries = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(DataError::parse(
                    &path,
                    i + 1,
                    format!("expected `KEY: values`, got `{}`", line.trim()),
                ));
            };
            entries.push((key.trim().to_string(), value.trim().to_string(), i + 1));
        }
        Ok(CalibFile { path, entries })
    }

    /// The file this came from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the key is present.
    pub fn has(&self, key: &str) -> bool {
        self.entries.iter().any(|(k, _, _)| k == key)
    }

    /// The value text of `key` (the first occurrence), or `MissingKey`.
    pub fn text(&self, key: &str) -> Result<&str> {
        self.entry(key).map(|(v, _)| v)
    }

    fn entry(&self, key: &str) -> Result<(&str, usize)> {
        self.entries
            .iter()
            .find(|(k, _, _)| k == key)
            .map(|(_, v, l)| (v.as_str(), *l))
            .ok_or_else(|| DataError::MissingKey {
                path: self.path.clone(),
                key: key.to_string(),
            })
    }

    /// The value of `key` as whitespace-separated numbers (parsed as f64, correctly rounded
    /// like Python's `float()`).
    pub fn floats(&self, key: &str) -> Result<Vec<f64>> {
        let (value, line) = self.entry(key)?;
        value
            .split_whitespace()
            .map(|tok| {
                tok.parse::<f64>().map_err(|_| {
                    DataError::parse(
                        &self.path,
                        line,
                        format!("key `{key}`: `{tok}` is not a number"),
                    )
                })
            })
            .collect()
    }

    /// The value of `key` as exactly `N` numbers.
    pub fn array<const N: usize>(&self, key: &str) -> Result<[f64; N]> {
        let v = self.floats(key)?;
        let line = self.entry(key)?.1;
        v.try_into().map_err(|v: Vec<f64>| {
            DataError::parse(
                &self.path,
                line,
                format!("key `{key}`: expected {N} numbers, found {}", v.len()),
            )
        })
    }

    /// The value of `key` as an `R`x`C` row-major matrix (exactly `R*C` numbers).
    pub fn matrix<const R: usize, const C: usize>(&self, key: &str) -> Result<[[f64; C]; R]> {
        let v = self.floats(key)?;
        let line = self.entry(key)?.1;
        if v.len() != R * C {
            return Err(DataError::parse(
                &self.path,
                line,
                format!(
                    "key `{key}`: expected {} numbers ({R}x{C}), found {}",
                    R * C,
                    v.len()
                ),
            ));
        }
        let mut m = [[0.0; C]; R];
        for r in 0..R {
            m[r].copy_from_slice(&v[r * C..(r + 1) * C]);
        }
        Ok(m)
    }
}

/// The rectified calibration of one camera of a KITTI Raw date (from `calib_cam_to_cam.txt`).
#[derive(Debug, Clone, PartialEq)]
pub struct RectifiedCamera {
    /// `P_rect_0x`: rectified camera-0 frame -> pixels of this camera.
    pub p_rect: Mat34,
    /// `S_rect_0x`: rectified image size `[width, height]` in pixels (as written, f64).
    pub s_rect: [f64; 2],
    /// `K_0x`: the *unrectified* intrinsics, when the file has them (KITTI's files do).
    pub k: Option<Mat3>,
}

impl RectifiedCamera {
    /// Rectified intrinsics as fractions of the image size: `fx / W`, `fy / H`, `cx / W`,
    /// `cy / H` with `W, H = S_rect_0x`. This is the form Monodepth2-family training uses
    /// (`K[0,:] *= W`, `K[1,:] *= H` at any resolution).
    pub fn normalised_intrinsics(&self) -> crate::dataset::NormalisedIntrinsics {
        let [w, h] = self.s_rect;
        crate::dataset::NormalisedIntrinsics {
            fx: self.p_rect[0][0] / w,
            fy: self.p_rect[1][1] / h,
            cx: self.p_rect[0][2] / w,
            cy: self.p_rect[1][2] / h,
        }
    }
}

/// `calib_cam_to_cam.txt` of a KITTI Raw date folder.
///
/// Required keys: `R_rect_00`, and `P_rect_0x`, `S_rect_0x` for x = 0..3. Optional: `K_0x`.
/// Other keys of the real file (`calib_time`, `corner_dist`, `D_0x`, `R_0x`, `T_0x`, ...)
/// are ignored.
#[derive(Debug, Clone, PartialEq)]
pub struct CamToCam {
    /// Cameras 00 (left grey), 01 (right grey), 02 (left colour), 03 (right colour).
    pub cameras: [RectifiedCamera; 4],
    /// `R_rect_00`: camera 0 -> rectified camera 0.
    pub r_rect_00: Mat3,
}

impl CamToCam {
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    /// Parses the content of a file (`path` is used in errors only).
    pub fn parse(path: impl AsRef<Path>, text: &str) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(path, text)?)
    }

    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        let camera = |x: usize| -> Result<RectifiedCamera> {
            let k_key = format!("K_0{x}");
            Ok(RectifiedCamera {
                p_rect: f.matrix::<3, 4>(&format!("P_rect_0{x}"))?,
                s_rect: f.array::<2>(&format!("S_rect_0{x}"))?,
                k: if f.has(&k_key) {
                    Some(f.matrix::<3, 3>(&k_key)?)
                } else {
                    None
                },
            })
        };
        Ok(CamToCam {
            r_rect_00: f.matrix::<3, 3>("R_rect_00")?,
            cameras: [camera(0)?, camera(1)?, camera(2)?, camera(3)?],
        })
    }

    /// Writes the file in KITTI's format (`%e` numbers), with the keys this reader needs plus
    /// `calib_time`, so files written here read back unchanged in Monodepth2's Python too.
    pub fn to_kitti_text(&self) -> String {
        let mut s = String::from("calib_time: 01-Jan-2026 00:00:00\n");
        for (x, cam) in self.cameras.iter().enumerate() {
            if let Some(k) = &cam.k {
                let _ = writeln!(s, "K_0{x}: {}", join(k.iter().flatten()));
            }
            let _ = writeln!(s, "S_rect_0{x}: {}", join(cam.s_rect.iter()));
            if x == 0 {
                let _ = writeln!(s, "R_rect_00: {}", join(self.r_rect_00.iter().flatten()));
            }
            let _ = writeln!(s, "P_rect_0{x}: {}", join(cam.p_rect.iter().flatten()));
        }
        s
    }
}

/// `calib_velo_to_cam.txt`: the rigid transform Velodyne -> camera 0 (unrectified).
#[derive(Debug, Clone, PartialEq)]
pub struct VeloToCam {
    /// `R` (3x3, row-major).
    pub r: Mat3,
    /// `T` (metres).
    pub t: [f64; 3],
}

impl VeloToCam {
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    pub fn parse(path: impl AsRef<Path>, text: &str) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(path, text)?)
    }

    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        Ok(VeloToCam {
            r: f.matrix::<3, 3>("R")?,
            t: f.array::<3>("T")?,
        })
    }

    /// `[R | T; 0 0 0 1]`, built exactly as Monodepth2 does (`hstack`, then `vstack`).
    pub fn to_mat4(&self) -> Mat4 {
        let mut m = IDENTITY4;
        for r in 0..3 {
            m[r][..3].copy_from_slice(&self.r[r]);
            m[r][3] = self.t[r];
        }
        m
    }

    /// Writes the file in KITTI's format.
    pub fn to_kitti_text(&self) -> String {
        format!(
            "calib_time: 01-Jan-2026 00:00:00\nR: {}\nT: {}\ndelta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n",
            join(self.r.iter().flatten()),
            join(self.t.iter())
        )
    }
}

/// `sequences/%02d/calib.txt` of KITTI Odometry: `P0`..`P3` (3x4, rectified camera 0 ->
/// pixels of camera x) and `Tr` (Velodyne -> camera 0, 3x4), when present.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryCalib {
    pub p: [Mat34; 4],
    /// `Tr` as a 4x4 transform; `None` when the file has no `Tr` line (it is not needed for
    /// training, only for LiDAR).
    pub tr: Option<Mat4>,
}

impl OdometryCalib {
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_calib(&CalibFile::read(path)?)
    }

    pub fn parse(path: impl AsRef<Path>, text: &str) -> Result<Self> {
        Self::from_calib(&CalibFile::parse(path, text)?)
    }

    pub fn from_calib(f: &CalibFile) -> Result<Self> {
        let tr = if f.has("Tr") {
            let m = f.matrix::<3, 4>("Tr")?;
            let mut t = IDENTITY4;
            t[..3].copy_from_slice(&m);
            Some(t)
        } else {
            None
        };
        Ok(OdometryCalib {
            p: [
                f.matrix("P0")?,
                f.matrix("P1")?,
                f.matrix("P2")?,
                f.matrix("P3")?,
            ],
            tr,
        })
    }

    /// Writes the file in KITTI Odometry's format (`%e` numbers).
    pub fn to_kitti_text(&self) -> String {
        let mut s = String::new();
        for (x, p) in self.p.iter().enumerate() {
            let _ = writeln!(s, "P{x}: {}", join(p.iter().flatten()));
        }
        if let Some(tr) = &self.tr {
            let _ = writeln!(s, "Tr: {}", join(tr[..3].iter().flatten()));
        }
        s
    }
}

/// Intrinsics of a 3x4 projection matrix as fractions of a `width` x `height` image.
pub fn normalise_projection(
    p: &Mat34,
    width: f64,
    height: f64,
) -> crate::dataset::NormalisedIntrinsics {
    crate::dataset::NormalisedIntrinsics {
        fx: p[0][0] / width,
        fy: p[1][1] / height,
        cx: p[0][2] / width,
        cy: p[1][2] / height,
    }
}

/// Numbers in KITTI's `%e` style; Rust's `{:e}` prints the shortest exact representation, so
/// values read back bit for bit.
fn join<'a>(values: impl Iterator<Item = &'a f64>) -> String {
    values
        .map(|v| format!("{v:e}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Matrix product of row-major matrices, summing `k` in increasing order (as a naive dot).
pub fn matmul<const N: usize, const K: usize, const M: usize>(
    a: &[[f64; K]; N],
    b: &[[f64; M]; K],
) -> [[f64; M]; N] {
    let mut out = [[0.0; M]; N];
    for i in 0..N {
        for j in 0..M {
            let mut acc = 0.0;
            for k in 0..K {
                acc += a[i][k] * b[k][j];
            }
            out[i][j] = acc;
        }
    }
    out
}
