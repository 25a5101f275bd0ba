//! Paths of the KITTI layouts and the writers for every file kind.
//!
//! PNGs are written with fixed encoder settings, so a given seed gives bit-identical files.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::SynthError;

/// The recording date of every synthetic drive (the folder name KITTI Raw groups drives by).
pub const DATE: &str = "2000_01_01";

/// Kinds of files written, for the summary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kind {
    Image,
    Velodyne,
    DepthGt,
    Semantic,
    MovingMask,
    Calibration,
    Poses,
    OdometryImage,
    Split,
}

impl Kind {
    pub const ALL: [Kind; 9] = [
        Kind::Image,
        Kind::Velodyne,
        Kind::DepthGt,
        Kind::Semantic,
        Kind::MovingMask,
        Kind::Calibration,
        Kind::Poses,
        Kind::OdometryImage,
        Kind::Split,
    ];
    pub fn label(self) -> &'static str {
        match self {
            Kind::Image => "colour images (image_02, image_03)",
            Kind::Velodyne => "velodyne scans (.bin)",
            Kind::DepthGt => "dense depth GT (proj_depth, uint16 x256)",
            Kind::Semantic => "semantic labels (extra)",
            Kind::MovingMask => "moving-object masks (extra)",
            Kind::Calibration => "calibration files",
            Kind::Poses => "pose and times files",
            Kind::OdometryImage => "odometry images",
            Kind::Split => "split files",
        }
    }
}

/// Files and bytes per [`Kind`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct FileCounts(pub [(usize, u64); 9]);

impl FileCounts {
    pub fn add(&mut self, kind: Kind, bytes: u64) {
        let e = &mut self.0[kind as usize];
        e.0 += 1;
        e.1 += bytes;
    }
    pub fn merge(mut self, o: FileCounts) -> FileCounts {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            a.0 += b.0;
            a.1 += b.1;
        }
        self
    }
    pub fn get(&self, kind: Kind) -> (usize, u64) {
        self.0[kind as usize]
    }
    pub fn total_bytes(&self) -> u64 {
        self.0.iter().map(|e| e.1).sum()
    }
}

/// `<out>/<date>/<date>_drive_%04d_sync`, drives numbered from 1.
pub fn drive_name(drive: usize) -> String {
    format!("{DATE}_drive_{:04}_sync", drive + 1)
}

pub fn drive_dir(out: &Path, drive: usize) -> PathBuf {
    out.join(DATE).join(drive_name(drive))
}

/// `image_02/data/%010d.png` and friends inside a drive folder; `cam` is 2 or 3.
pub fn raw_image_path(out: &Path, drive: usize, cam: usize, frame: usize) -> PathBuf {
    drive_dir(out, drive)
        .join(format!("image_{cam:02}"))
        .join("data")
        .join(format!("{frame:010}.png"))
}
pub fn velodyne_path(out: &Path, drive: usize, frame: usize) -> PathBuf {
    drive_dir(out, drive)
        .join("velodyne_points")
        .join("data")
        .join(format!("{frame:010}.bin"))
}
pub fn depth_gt_path(out: &Path, drive: usize, cam: usize, frame: usize) -> PathBuf {
    drive_dir(out, drive)
        .join("proj_depth")
        .join("groundtruth")
        .join(format!("image_{cam:02}"))
        .join(format!("{frame:010}.png"))
}
/// Extra (not KITTI): per-pixel [`crate::scene::Class`] of camera `cam`.
pub fn semantic_path(out: &Path, drive: usize, cam: usize, frame: usize) -> PathBuf {
    drive_dir(out, drive)
        .join("semantic")
        .join(format!("image_{cam:02}"))
        .join(format!("{frame:010}.png"))
}
/// Extra (not KITTI): 255 where a moving car covers any part of the pixel.
pub fn moving_mask_path(out: &Path, drive: usize, cam: usize, frame: usize) -> PathBuf {
    drive_dir(out, drive)
        .join("moving_mask")
        .join(format!("image_{cam:02}"))
        .join(format!("{frame:010}.png"))
}
/// Extra (not KITTI): camera-2 poses `T_w_c2`, one 3x4 row-major line per frame, in the
/// frame of the drive's first camera-0 pose (the world of the odometry poses file).
pub fn poses_cam2_path(out: &Path, drive: usize) -> PathBuf {
    drive_dir(out, drive).join("poses_cam2.txt")
}
pub fn odometry_sequence_dir(out: &Path, seq: usize) -> PathBuf {
    out.join("odometry")
        .join("sequences")
        .join(format!("{seq:02}"))
}
/// `odometry/sequences/%02d/image_%d/%06d.png`; `cam` is 2 or 3.
pub fn odometry_image_path(out: &Path, seq: usize, cam: usize, frame: usize) -> PathBuf {
    odometry_sequence_dir(out, seq)
        .join(format!("image_{cam}"))
        .join(format!("{frame:06}.png"))
}
pub fn odometry_poses_path(out: &Path, seq: usize) -> PathBuf {
    out.join("odometry")
        .join("poses")
        .join(format!("{seq:02}.txt"))
}

fn create(path: &Path) -> Result<BufWriter<File>, SynthError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| SynthError::io(dir, e))?;
    }
    Ok(BufWriter::new(
        File::create(path).map_err(|e| SynthError::io(path, e))?,
    ))
}

fn file_len(path: &Path) -> Result<u64, SynthError> {
    Ok(std::fs::metadata(path)
        .map_err(|e| SynthError::io(path, e))?
        .len())
}

/// Writes a text file; returns its size.
pub fn write_text(path: &Path, text: &str) -> Result<u64, SynthError> {
    let mut w = create(path)?;
    w.write_all(text.as_bytes())
        .and_then(|_| w.flush())
        .map_err(|e| SynthError::io(path, e))?;
    Ok(text.len() as u64)
}

/// 8-bit PNG, `channels` 1 (grey) or 3 (RGB), row-major `[height, width, channels]`.
pub fn write_png8(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    data: &[u8],
) -> Result<u64, SynthError> {
    let w = create(path)?;
    let mut enc = png::Encoder::new(w, width as u32, height as u32);
    enc.set_color(if channels == 3 {
        png::ColorType::Rgb
    } else {
        png::ColorType::Grayscale
    });
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let err = |e: png::EncodingError| SynthError::Input {
        path: path.into(),
        message: format!("PNG encoding: {e}"),
    };
    let mut writer = enc.write_header().map_err(err)?;
    writer.write_image_data(data).map_err(err)?;
    writer.finish().map_err(err)?;
    file_len(path)
}

/// Velodyne `.bin`: little-endian float32 `x, y, z, reflectance` per point.
pub fn write_velodyne(path: &Path, points: &[[f32; 4]]) -> Result<u64, SynthError> {
    let mut w = create(path)?;
    let mut buf = Vec::with_capacity(points.len() * 16);
    for p in points {
        for v in p {
            buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    w.write_all(&buf)
        .and_then(|_| w.flush())
        .map_err(|e| SynthError::io(path, e))?;
    Ok(buf.len() as u64)
}

/// Hard link `dst -> src`, or a copy where the file system refuses links. Returns the size
/// and whether it linked.
pub fn link_or_copy(src: &Path, dst: &Path) -> Result<(u64, bool), SynthError> {
    if let Some(dir) = dst.parent() {
        std::fs::create_dir_all(dir).map_err(|e| SynthError::io(dir, e))?;
    }
    if dst.exists() {
        std::fs::remove_file(dst).map_err(|e| SynthError::io(dst, e))?;
    }
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok((file_len(dst)?, true));
    }
    let n = std::fs::copy(src, dst).map_err(|e| SynthError::io(dst, e))?;
    Ok((n, false))
}
