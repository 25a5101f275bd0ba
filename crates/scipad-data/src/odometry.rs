//! The KITTI Odometry dataset kind, and its pose files.
//!
//! Layout (relative to the dataset root):
//! ```text
//! sequences/%02d/image_2/%06d.{png,jpg}   left colour camera (`l`)
//! sequences/%02d/image_3/%06d.{png,jpg}   right colour camera (`r`)
//! sequences/%02d/calib.txt                P0..P3 (and Tr)
//! poses/%02d.txt                          one 3x4 row-major [R|t] per line (camera 0 -> world,
//!                                         world = camera 0 at the first frame)
//! ```
//! `calib.txt` has no image size, so [`IntrinsicsChoice::Calibration`] reads the size from
//! the header of the sequence's first frame.

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use crate::calib::{normalise_projection, Mat4, OdometryCalib, IDENTITY4};
use crate::dataset::{
    frames_by_number, kitti_candidate, Candidate, DatasetKind, DatasetOptions, IndexedDataset,
    IntrinsicsChoice, NormalisedIntrinsics,
};
use crate::error::{DataError, Result};
use crate::source::{join_key, Source};
use crate::split::{read_split, OdomSplitLine, Side, Split};

/// `sequences/%02d/image_{2,3}`.
pub fn image_dir(sequence: u32, side: Side) -> String {
    format!("sequences/{sequence:02}/image_{}", side.camera())
}

/// Key of a frame with the given extension.
pub fn frame_key(sequence: u32, side: Side, frame: u32, ext: &str) -> String {
    format!("{}/{frame:06}.{ext}", image_dir(sequence, side))
}

/// Key of a sequence's `calib.txt`.
pub fn calib_key(sequence: u32) -> String {
    format!("sequences/{sequence:02}/calib.txt")
}

/// Key of a sequence's ground-truth poses.
pub fn poses_key(sequence: u32) -> String {
    format!("poses/{sequence:02}.txt")
}

/// Parses a pose file: each non-blank line is 12 numbers, a 3x4 row-major `[R|t]`, returned
/// as 4x4 (last row `0 0 0 1`). `path` is used in errors only.
pub fn parse_poses(path: impl AsRef<Path>, text: &str) -> Result<Vec<Mat4>> {
    let path = path.as_ref();
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let mut m = IDENTITY4;
        let mut n = 0usize;
        for tok in line.split_whitespace() {
            let v: f64 = tok
                .parse()
                .map_err(|_| DataError::parse(path, i + 1, format!("`{tok}` is not a number")))?;
            if n < 12 {
                m[n / 4][n % 4] = v;
            }
            n += 1;
        }
        if n != 12 {
            return Err(DataError::parse(
                path,
                i + 1,
                format!("expected 12 numbers (3x4 row-major pose), found {n}"),
            ));
        }
        out.push(m);
    }
    Ok(out)
}

/// Reads a pose file from disk.
pub fn read_poses(path: impl AsRef<Path>) -> Result<Vec<Mat4>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_poses(path, &text)
}

fn read_text(source: &dyn Source, key: &str) -> Result<String> {
    String::from_utf8(source.read(key)?)
        .map_err(|_| DataError::format(source.location(key), "not UTF-8 text"))
}

/// Reads a sequence's `calib.txt` through a source.
pub fn read_calib(source: &dyn Source, sequence: u32) -> Result<OdometryCalib> {
    let key = calib_key(sequence);
    OdometryCalib::parse(source.location(&key), &read_text(source, &key)?)
}

/// Reads a sequence's poses through a source.
pub fn read_sequence_poses(source: &dyn Source, sequence: u32) -> Result<Vec<Mat4>> {
    let key = poses_key(sequence);
    parse_poses(source.location(&key), &read_text(source, &key)?)
}

/// Width and height of an encoded PNG/JPEG, from its header.
fn image_size(source: &dyn Source, key: &str) -> Result<(u32, u32)> {
    let bytes = source.read(key)?;
    image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::image(source.location(key), e.to_string()))?
        .into_dimensions()
        .map_err(|e| DataError::image(source.location(key), e.to_string()))
}

/// Every left-camera frame of every sequence (used without a split file).
fn all_left_frames(source: &dyn Source) -> Result<Vec<OdomSplitLine>> {
    let mut out = Vec::new();
    for seq in source.list_dir("sequences")?.dirs {
        let Ok(sequence) = seq.parse::<u32>() else {
            continue;
        };
        let files = source.list_dir(&image_dir(sequence, Side::Left))?.files;
        let mut frames: Vec<i64> = frames_by_number(&files).into_keys().collect();
        frames.sort_unstable();
        out.extend(
            frames
                .into_iter()
                .filter_map(|f| u32::try_from(f).ok())
                .map(|frame| OdomSplitLine {
                    sequence,
                    frame,
                    side: Side::Left,
                    line: 0,
                }),
        );
    }
    Ok(out)
}

/// Opens a KITTI Odometry dataset on `source` (see [`crate::dataset::open_dataset`]).
pub fn open(source: Arc<dyn Source>, options: &DatasetOptions) -> Result<IndexedDataset> {
    let (lines, from_split, summary) = match &options.split {
        Some(path) => match read_split(path)? {
            Split::Odometry(lines) => {
                let n = lines.len();
                (
                    lines,
                    true,
                    format!("split {} with {n} lines", path.display()),
                )
            }
            Split::Raw(_) => {
                return Err(DataError::parse(
                    path,
                    1,
                    "this is a KITTI Raw split (`FOLDER FRAME SIDE`), the dataset is Odometry",
                ))
            }
        },
        None => (
            all_left_frames(source.as_ref())?,
            false,
            "all image_2 frames".to_string(),
        ),
    };

    let mut listings: HashMap<(u32, Side), HashMap<i64, String>> = HashMap::new();
    let mut intrinsics: HashMap<(u32, Side), NormalisedIntrinsics> = HashMap::new();
    let mut candidates: Vec<Candidate> = Vec::with_capacity(lines.len());
    for line in &lines {
        let key = (line.sequence, line.side);
        if let Entry::Vacant(slot) = listings.entry(key) {
            let files = source.list_dir(&image_dir(line.sequence, line.side))?.files;
            slot.insert(frames_by_number(&files));
        }
        let frames = &listings[&key];
        let dir = image_dir(line.sequence, line.side);
        let k = match options.intrinsics {
            IntrinsicsChoice::Monodepth2 => NormalisedIntrinsics::MONODEPTH2,
            IntrinsicsChoice::Calibration => match intrinsics.get(&key) {
                Some(k) => *k,
                None => {
                    let calib = read_calib(source.as_ref(), line.sequence)?;
                    let mut names: Vec<&String> = frames.values().collect();
                    names.sort();
                    let first = names.first().ok_or_else(|| {
                        DataError::Invalid(format!(
                            "{}: no frames to read the image size from",
                            source.location(&dir)
                        ))
                    })?;
                    let (w, h) = image_size(source.as_ref(), &join_key(&dir, first))?;
                    let k = normalise_projection(&calib.p[line.side.camera()], w as f64, h as f64);
                    intrinsics.insert(key, k);
                    k
                }
            },
        };
        let c = kitti_candidate(
            line.to_line(),
            &dir,
            line.frame as i64,
            &options.offsets,
            frames,
            |n, ext| format!("{n:06}.{ext}"),
            k,
            line.side,
        );
        if from_split || c.missing.is_none() {
            candidates.push(c);
        }
    }
    Ok(IndexedDataset::build(
        DatasetKind::KittiOdometry,
        source,
        candidates,
        options.missing,
        summary,
    ))
}
