//! Split files in the format every Monodepth2-family project uses.
//!
//! - KITTI Raw: `2011_09_26/2011_09_26_drive_0002_sync 0000000069 l` (folder relative to the
//!   dataset root, frame index with or without zero padding, side).
//! - KITTI Odometry: `8 4056 r` (sequence, frame index, side).
//!
//! Side `l` is the left colour camera (Raw `image_02`, Odometry `image_2`), `r` the right
//! (`image_03` / `image_3`). Blank lines are skipped; anything else malformed is a
//! [`DataError::Parse`] naming the file and 1-based line.

use std::fmt;
use std::path::Path;

use crate::error::{DataError, Result};

/// Which colour camera of the stereo rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// `l`: camera 2 (`image_02` in Raw, `image_2` in Odometry).
    Left,
    /// `r`: camera 3 (`image_03` in Raw, `image_3` in Odometry).
    Right,
}

impl Side {
    /// KITTI camera number: 2 (left) or 3 (right).
    pub fn camera(self) -> usize {
        match self {
            Side::Left => 2,
            Side::Right => 3,
        }
    }

    /// The split-file letter.
    pub fn letter(self) -> char {
        match self {
            Side::Left => 'l',
            Side::Right => 'r',
        }
    }

    fn parse(token: &str) -> Option<Side> {
        match token {
            "l" => Some(Side::Left),
            "r" => Some(Side::Right),
            _ => None,
        }
    }
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.letter())
    }
}

/// One line of a KITTI Raw split.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawSplitLine {
    /// `2011_09_26/2011_09_26_drive_0002_sync`: date folder / drive folder.
    pub folder: String,
    pub frame: u32,
    pub side: Side,
    /// 1-based line number in the split file.
    pub line: usize,
}

impl RawSplitLine {
    /// The date part of `folder` (`2011_09_26`), where the calibration files live.
    pub fn date(&self) -> &str {
        self.folder.split('/').next().unwrap_or("")
    }

    /// The line as written in KITTI's format (frame zero-padded to 10 digits).
    pub fn to_line(&self) -> String {
        format!("{} {:010} {}", self.folder, self.frame, self.side)
    }
}

/// One line of a KITTI Odometry split.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OdomSplitLine {
    pub sequence: u32,
    pub frame: u32,
    pub side: Side,
    /// 1-based line number in the split file.
    pub line: usize,
}

impl OdomSplitLine {
    /// The line as written in KITTI's format.
    pub fn to_line(&self) -> String {
        format!("{} {} {}", self.sequence, self.frame, self.side)
    }
}

/// A whole split file, of either kind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Split {
    Raw(Vec<RawSplitLine>),
    Odometry(Vec<OdomSplitLine>),
}

impl Split {
    pub fn len(&self) -> usize {
        match self {
            Split::Raw(v) => v.len(),
            Split::Odometry(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Splits a line into exactly three whitespace-separated fields.
fn fields<'a>(path: &Path, line_no: usize, line: &'a str) -> Result<[&'a str; 3]> {
    let f: Vec<&str> = line.split_whitespace().collect();
    <[&str; 3]>::try_from(f).map_err(|f| {
        DataError::parse(
            path,
            line_no,
            format!(
                "expected 3 fields `FOLDER FRAME SIDE`, found {}: `{}`",
                f.len(),
                line.trim()
            ),
        )
    })
}

fn frame_number(path: &Path, line_no: usize, tok: &str) -> Result<u32> {
    if !tok.bytes().all(|b| b.is_ascii_digit()) {
        return Err(DataError::parse(
            path,
            line_no,
            format!("frame `{tok}` is not a non-negative integer"),
        ));
    }
    tok.parse()
        .map_err(|_| DataError::parse(path, line_no, format!("frame `{tok}` is out of range")))
}

fn side(path: &Path, line_no: usize, tok: &str) -> Result<Side> {
    Side::parse(tok)
        .ok_or_else(|| DataError::parse(path, line_no, format!("side `{tok}` is not `l` or `r`")))
}

/// Parses a KITTI Raw split (`path` is used in errors only).
pub fn parse_raw_split(path: impl AsRef<Path>, text: &str) -> Result<Vec<RawSplitLine>> {
    let path = path.as_ref();
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let [folder, frame, s] = fields(path, i + 1, line)?;
        let parts: Vec<&str> = folder.split('/').collect();
        if parts.len() != 2
            || parts
                .iter()
                .any(|p| p.is_empty() || *p == "." || *p == "..")
        {
            return Err(DataError::parse(path, i + 1, format!("folder `{folder}` is not `DATE/DRIVE` (e.g. 2011_09_26/2011_09_26_drive_0002_sync)")));
        }
        out.push(RawSplitLine {
            folder: folder.to_string(),
            frame: frame_number(path, i + 1, frame)?,
            side: side(path, i + 1, s)?,
            line: i + 1,
        });
    }
    Ok(out)
}

/// Parses a KITTI Odometry split (`path` is used in errors only).
pub fn parse_odom_split(path: impl AsRef<Path>, text: &str) -> Result<Vec<OdomSplitLine>> {
    let path = path.as_ref();
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let [seq, frame, s] = fields(path, i + 1, line)?;
        let sequence = frame_number(path, i + 1, seq).map_err(|_| {
            DataError::parse(
                path,
                i + 1,
                format!("sequence `{seq}` is not a non-negative integer"),
            )
        })?;
        out.push(OdomSplitLine {
            sequence,
            frame: frame_number(path, i + 1, frame)?,
            side: side(path, i + 1, s)?,
            line: i + 1,
        });
    }
    Ok(out)
}

/// Parses a split of either kind: the first non-blank line decides (a `/` in the first field
/// means KITTI Raw, otherwise Odometry). An empty file is an empty Raw split.
pub fn parse_split(path: impl AsRef<Path>, text: &str) -> Result<Split> {
    let first = text.lines().find(|l| !l.trim().is_empty());
    match first.and_then(|l| l.split_whitespace().next()) {
        Some(f) if !f.contains('/') => Ok(Split::Odometry(parse_odom_split(path, text)?)),
        _ => Ok(Split::Raw(parse_raw_split(path, text)?)),
    }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// Reads a KITTI Raw split file.
pub fn read_raw_split(path: impl AsRef<Path>) -> Result<Vec<RawSplitLine>> {
    let path = path.as_ref();
    parse_raw_split(path, &read_text(path)?)
}

/// Reads a KITTI Odometry split file.
pub fn read_odom_split(path: impl AsRef<Path>) -> Result<Vec<OdomSplitLine>> {
    let path = path.as_ref();
    parse_odom_split(path, &read_text(path)?)
}

/// Reads a split file of either kind (see [`parse_split`]).
pub fn read_split(path: impl AsRef<Path>) -> Result<Split> {
    let path = path.as_ref();
    parse_split(path, &read_text(path)?)
}
