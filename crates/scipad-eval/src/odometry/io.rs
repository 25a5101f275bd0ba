//! KITTI pose files: one pose a line, the 12 numbers of the row-major 3x4 `[R | t]`
//! (camera-to-world), separated by whitespace.

use std::fmt::Write as _;
use std::path::Path;

use super::pose::Pose;
use super::OdometryError;

/// Reads a KITTI pose file.
///
/// Each non-empty line must hold exactly 12 finite numbers. Trailing blank lines are
/// ignored; a blank line before the last pose is an error (it would shift every later frame).
/// Errors name the file and the 1-based line number.
pub fn read_kitti_poses(path: impl AsRef<Path>) -> Result<Vec<Pose>, OdometryError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| OdometryError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_kitti_poses(&text, path)
}

/// Parses the text of a KITTI pose file; `path` only names the source in errors.
pub fn parse_kitti_poses(text: &str, path: &Path) -> Result<Vec<Pose>, OdometryError> {
    let lines: Vec<&str> = text.lines().collect();
    let used = lines
        .iter()
        .rposition(|l| !l.trim().is_empty())
        .map_or(0, |i| i + 1);
    if used == 0 {
        return Err(OdometryError::EmptyFile {
            path: path.to_path_buf(),
        });
    }
    let parse_error = |line: usize, message: String| OdometryError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut poses = Vec::with_capacity(used);
    for (i, line) in lines[..used].iter().enumerate() {
        let line_no = i + 1;
        let tokens: Vec<&str> = line.split_whitespace().collect();
        if tokens.is_empty() {
            return Err(parse_error(
                line_no,
                "empty line before the last pose (every line must hold one pose)".into(),
            ));
        }
        if tokens.len() != 12 {
            return Err(parse_error(
                line_no,
                format!(
                    "expected 12 numbers (a row-major 3x4 pose), found {}",
                    tokens.len()
                ),
            ));
        }
        let mut m = [0.0; 12];
        for (k, tok) in tokens.iter().enumerate() {
            let v: f64 = tok.parse().map_err(|_| {
                parse_error(line_no, format!("number {} is not numeric: {tok:?}", k + 1))
            })?;
            if !v.is_finite() {
                return Err(parse_error(
                    line_no,
                    format!("number {} is not finite: {tok:?}", k + 1),
                ));
            }
            m[k] = v;
        }
        poses.push(Pose::from_row_major_3x4(&m));
    }
    Ok(poses)
}

/// Formats poses as a KITTI pose file: 12 numbers a line, space-separated, each in the
/// shortest scientific notation that reads back to the same f64.
pub fn format_kitti_poses(poses: &[Pose]) -> String {
    let mut out = String::with_capacity(poses.len() * 12 * 24);
    for pose in poses {
        for (k, v) in pose.to_row_major_3x4().iter().enumerate() {
            if k > 0 {
                out.push(' ');
            }
            let _ = write!(out, "{v:e}");
        }
        out.push('\n');
    }
    out
}

/// Writes a KITTI pose file (see [`format_kitti_poses`]); values read back bit for bit.
pub fn write_kitti_poses(path: impl AsRef<Path>, poses: &[Pose]) -> Result<(), OdometryError> {
    let path = path.as_ref();
    std::fs::write(path, format_kitti_poses(poses)).map_err(|source| OdometryError::Io {
        path: path.to_path_buf(),
        source,
    })
}
