//! Users' own footage: folders of frames plus an intrinsics file.
//!
//! Layout (relative to the dataset root):
//! ```text
//! intrinsics.json            intrinsics of every sequence (unless a sequence has its own)
//! *.png|*.jpg|*.jpeg         frames of one sequence at the root (optional)
//! <name>/*.png|*.jpg|*.jpeg  frames of sequence <name> (any number of sub-folders)
//! <name>/intrinsics.json     intrinsics of sequence <name> (optional)
//! ```
//! Frames of a sequence are ordered by file name (byte order, so zero-pad your numbers).
//! Snippets are every frame for which all offsets fall inside its sequence; offsets count
//! frames in that order. The footage is monocular: snippets say [`Side::Left`].
//! A split file is not used for this kind. The intrinsics file always applies
//! ([`crate::dataset::IntrinsicsChoice`] concerns KITTI's calibration only).
//!
//! `intrinsics.json` is one of:
//! - a 3x3 matrix of fractions of width/height, as Manydepth ships it:
//!   `[[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]`;
//! - `{"fx": 0.58, "fy": 1.92, "cx": 0.5, "cy": 0.5}`: fractions of width/height;
//! - `{"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9, "width": 1242, "height": 375}`:
//!   pixels, measured on an image of that size.
//!
//! Unknown keys are rejected (a typo such as `"f_x"` must not silently fall back to
//! something); so are fractions above 16, which are surely pixels given without a size.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::dataset::{
    Candidate, DatasetKind, DatasetOptions, FrameRef, IndexedDataset, NormalisedIntrinsics,
    SnippetRef,
};
use crate::error::{DataError, Result};
use crate::source::{join_key, Source};
use crate::split::Side;

/// The file name looked up in each sequence folder and at the root.
pub const INTRINSICS_FILE: &str = "intrinsics.json";

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IntrinsicsObject {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: Option<f64>,
    height: Option<f64>,
}

/// Parses an intrinsics file (see the module doc); `path` is used in errors only.
pub fn parse_intrinsics(path: impl AsRef<Path>, text: &str) -> Result<NormalisedIntrinsics> {
    let path = path.as_ref();
    let bad = |m: String| DataError::format(path, m);
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| bad(format!("not valid JSON: {e}")))?;
    let k =
        match value {
            serde_json::Value::Array(_) => {
                let m: [[f64; 3]; 3] = serde_json::from_value(value)
                    .map_err(|e| bad(format!("expected a 3x3 matrix of numbers: {e}")))?;
                if m[0][1] != 0.0 || m[1][0] != 0.0 || m[2] != [0.0, 0.0, 1.0] {
                    return Err(bad("expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]".into()));
                }
                NormalisedIntrinsics {
                    fx: m[0][0],
                    fy: m[1][1],
                    cx: m[0][2],
                    cy: m[1][2],
                }
            }
            serde_json::Value::Object(_) => {
                let o: IntrinsicsObject =
                    serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
                match (o.width, o.height) {
                    (Some(w), Some(h)) => {
                        if !(w > 0.0 && h > 0.0) {
                            return Err(bad(format!("width {w} and height {h} must be positive")));
                        }
                        NormalisedIntrinsics::from_pixels(o.fx, o.fy, o.cx, o.cy, w, h)
                    }
                    (None, None) => NormalisedIntrinsics {
                        fx: o.fx,
                        fy: o.fy,
                        cx: o.cx,
                        cy: o.cy,
                    },
                    _ => return Err(bad(
                        "give both `width` and `height` (pixel intrinsics) or neither (fractions)"
                            .into(),
                    )),
                }
            }
            _ => {
                return Err(bad(
                    "expected a 3x3 matrix or an object with fx, fy, cx, cy".into(),
                ))
            }
        };
    let all = [k.fx, k.fy, k.cx, k.cy];
    if all.iter().any(|v| !v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
        return Err(bad(format!(
            "fx, fy must be positive and all values finite, got {k:?}"
        )));
    }
    if all.iter().any(|v| v.abs() > 16.0) {
        return Err(bad(format!(
            "values {k:?} look like pixels: give `width` and `height`, or fractions of the image size"
        )));
    }
    Ok(k)
}

/// Reads an intrinsics file from disk.
pub fn read_intrinsics(path: impl AsRef<Path>) -> Result<NormalisedIntrinsics> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_intrinsics(path, &text)
}

fn is_frame(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    !name.starts_with('.')
        && (lower.ends_with(".png") || lower.ends_with(".jpg") || lower.ends_with(".jpeg"))
}

fn source_intrinsics(source: &dyn Source, key: &str) -> Result<NormalisedIntrinsics> {
    let bytes = source.read(key)?;
    let text = String::from_utf8(bytes)
        .map_err(|_| DataError::format(source.location(key), "not UTF-8 text"))?;
    parse_intrinsics(source.location(key), &text)
}

/// Opens an own-frames dataset on `source` (see [`crate::dataset::open_dataset`]).
pub fn open(source: Arc<dyn Source>, options: &DatasetOptions) -> Result<IndexedDataset> {
    if let Some(split) = &options.split {
        return Err(DataError::Invalid(format!(
            "split {} given, but own-frames datasets take every frame with its neighbours (no split file)",
            split.display()
        )));
    }
    let override_k = options
        .intrinsics_file
        .as_ref()
        .map(read_intrinsics)
        .transpose()?;
    let root = source.list_dir("")?;
    let root_has_k = root.files.iter().any(|f| f == INTRINSICS_FILE);

    // (sequence folder, its frames in order)
    let mut sequences: Vec<(String, Vec<String>)> = Vec::new();
    let root_frames: Vec<String> = root.files.iter().filter(|f| is_frame(f)).cloned().collect();
    if !root_frames.is_empty() {
        sequences.push((String::new(), root_frames));
    }
    let mut seq_has_k = Vec::new();
    for dir in &root.dirs {
        let listing = source.list_dir(dir)?;
        let frames: Vec<String> = listing
            .files
            .iter()
            .filter(|f| is_frame(f))
            .cloned()
            .collect();
        if !frames.is_empty() {
            seq_has_k.push((
                dir.clone(),
                listing.files.iter().any(|f| f == INTRINSICS_FILE),
            ));
            sequences.push((dir.clone(), frames));
        }
    }
    if sequences.is_empty() {
        return Err(DataError::Invalid(format!(
            "{}: no frames (*.png, *.jpg) at the root or in its sub-folders",
            source.location("")
        )));
    }

    let root_k = if override_k.is_none() && root_has_k {
        Some(source_intrinsics(source.as_ref(), INTRINSICS_FILE)?)
    } else {
        None
    };
    let mut candidates = Vec::new();
    let mut total_frames = 0usize;
    for (dir, frames) in &sequences {
        total_frames += frames.len();
        let own_k = seq_has_k.iter().any(|(d, has)| d == dir && *has);
        let k = match (override_k, own_k, root_k) {
            (Some(k), _, _) => k,
            (None, true, _) => source_intrinsics(source.as_ref(), &join_key(dir, INTRINSICS_FILE))?,
            (None, false, Some(k)) => k,
            (None, false, None) => {
                let wanted = PathBuf::from(source.location(INTRINSICS_FILE));
                return Err(DataError::io(
                    wanted,
                    std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        format!("no intrinsics file for the frames in `{}` (looked in that folder and at the root)", source.location(dir)),
                    ),
                ));
            }
        };
        let n = frames.len() as i64;
        for i in 0..n {
            let idx: Vec<i64> = options.offsets.iter().map(|&o| i + o as i64).collect();
            if idx.iter().any(|&j| j < 0 || j >= n) {
                continue;
            }
            let refs: Vec<FrameRef> = options
                .offsets
                .iter()
                .zip(&idx)
                .map(|(&offset, &j)| FrameRef {
                    offset,
                    key: join_key(dir, &frames[j as usize]),
                })
                .collect();
            let id = join_key(dir, &frames[i as usize]);
            candidates.push(Candidate {
                snippet: SnippetRef {
                    id,
                    frames: refs,
                    intrinsics: k,
                    side: Side::Left,
                },
                missing: None,
            });
        }
    }
    let summary = format!("{} sequences, {total_frames} frames", sequences.len());
    Ok(IndexedDataset::build(
        DatasetKind::OwnFrames,
        source,
        candidates,
        options.missing,
        summary,
    ))
}
