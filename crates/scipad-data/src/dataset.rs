//! The interface every dataset kind implements, and [`open_dataset`], which picks the kind.
//!
//! A dataset is an *index of snippets*: a target frame plus its neighbours (offsets, default
//! `[0, -1, 1]`, target first), each frame named by a key relative to the dataset root, plus
//! the intrinsics of the camera that took them. Reading bytes goes through the dataset's
//! [`Source`] (local folder or object storage), so decoding, resizing and augmentation
//! (`decode`, `resize`, `augment`, `snippet`) never see paths or URLs.
//!
//! ```text
//! open_dataset(location, options) -> Box<dyn Dataset>
//!   ds.len()            number of snippets
//!   ds.snippet(i)       SnippetRef { id, frames: [FrameRef { offset, key }], intrinsics, side }
//!   ds.read(key)        bytes of one file (a frame of a snippet, a calibration file, ...)
//! ```
//!
//! Kinds (detected from the folder, or given in [`DatasetOptions::kind`]):
//! - [`DatasetKind::KittiRaw`] (`crate::raw`): a root with date folders `2011_09_26/...`;
//! - [`DatasetKind::KittiOdometry`] (`crate::odometry`): a root with `sequences/`;
//! - [`DatasetKind::OwnFrames`] (`crate::own_frames`): anything else: folders of frames plus
//!   an `intrinsics.json`.
//!
//! Missing neighbours (e.g. the first frame of a drive has no `-1`): by default the index
//! keeps the snippet and [`Dataset::snippet`] returns [`DataError::MissingFrame`] naming the
//! file, so a wrong split is noticed; with [`MissingNeighbour::Skip`] such snippets are
//! dropped when the index is built, and the count is logged and reported by
//! [`Dataset::skipped`]. Frame existence is established by listing each frame folder once
//! when the dataset is opened (one listing per drive and side, not one request per frame).

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::Arc;

use crate::error::{DataError, Result};
use crate::source::{open_source, Source};
pub use crate::split::Side;

/// Intrinsics as fractions of image width/height (Monodepth2's convention: `K[0,:] *= W`,
/// `K[1,:] *= H`), so they stay valid at any resize. From calibration: `fx / W_calib` etc.
/// The pixel coordinate convention is that of the calibration (KITTI: `P_rect` columns);
/// Monodepth2 applies `K` scaled this way to pixel indices `0..W-1` directly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalisedIntrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl NormalisedIntrinsics {
    /// Monodepth2's fixed KITTI intrinsics (`kitti_dataset.py`): fx 0.58, fy 1.92, cx = cy = 0.5.
    pub const MONODEPTH2: NormalisedIntrinsics = NormalisedIntrinsics {
        fx: 0.58,
        fy: 1.92,
        cx: 0.5,
        cy: 0.5,
    };

    /// From pixel values measured on a `width` x `height` image.
    pub fn from_pixels(fx: f64, fy: f64, cx: f64, cy: f64, width: f64, height: f64) -> Self {
        NormalisedIntrinsics {
            fx: fx / width,
            fy: fy / height,
            cx: cx / width,
            cy: cy / height,
        }
    }

    /// The 3x3 pixel intrinsic matrix (row-major) at a `width` x `height` resolution.
    pub fn to_pixels(&self, width: f64, height: f64) -> [[f64; 3]; 3] {
        [
            [self.fx * width, 0.0, self.cx * width],
            [0.0, self.fy * height, self.cy * height],
            [0.0, 0.0, 1.0],
        ]
    }
}

/// One frame of a snippet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRef {
    /// Offset from the target frame (0 = target).
    pub offset: i32,
    /// Path relative to the dataset root (`/`-separated), to pass to [`Dataset::read`].
    pub key: String,
}

/// A training sample before decoding: which files, and which camera.
#[derive(Debug, Clone, PartialEq)]
pub struct SnippetRef {
    /// The split line (KITTI kinds, in KITTI's format) or the target frame key (own frames).
    pub id: String,
    /// One frame per offset, in the order of [`DatasetOptions::offsets`].
    pub frames: Vec<FrameRef>,
    pub intrinsics: NormalisedIntrinsics,
    pub side: Side,
}

/// What every dataset kind provides (see the module doc).
pub trait Dataset: Send + Sync {
    /// Number of snippets in the index.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Snippet `index`: paths resolved, neighbours checked (a missing frame is an error
    /// naming it, under [`MissingNeighbour::Error`]).
    fn snippet(&self, index: usize) -> Result<SnippetRef>;
    /// Bytes of one file, via the dataset's source.
    fn read(&self, key: &str) -> Result<Vec<u8>>;
    /// One-line summary for logs.
    fn describe(&self) -> String;
    /// Snippets dropped at open because a frame was missing ([`MissingNeighbour::Skip`]).
    fn skipped(&self) -> usize;
    fn kind(&self) -> DatasetKind;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatasetKind {
    KittiRaw,
    KittiOdometry,
    OwnFrames,
}

impl std::fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DatasetKind::KittiRaw => "KITTI Raw",
            DatasetKind::KittiOdometry => "KITTI Odometry",
            DatasetKind::OwnFrames => "own frames",
        })
    }
}

/// Which intrinsics snippets carry (KITTI kinds; own frames always use their intrinsics file).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IntrinsicsChoice {
    /// [`NormalisedIntrinsics::MONODEPTH2`], what Monodepth2-family training uses.
    #[default]
    Monodepth2,
    /// The rectified camera's `P_rect_0x` / `Px` divided by its image size.
    Calibration,
}

/// What to do when a frame of a snippet does not exist.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MissingNeighbour {
    /// Keep the snippet; [`Dataset::snippet`] returns [`DataError::MissingFrame`].
    #[default]
    Error,
    /// Drop such snippets when building the index (counted, logged).
    Skip,
}

/// How to open a dataset.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// `None`: detect from the folder's contents.
    pub kind: Option<DatasetKind>,
    /// A split file on local disk (KITTI kinds). `None`: every left-camera frame of every
    /// drive/sequence whose neighbours all exist.
    pub split: Option<PathBuf>,
    /// Frame offsets, target first. Default `[0, -1, 1]`.
    pub offsets: Vec<i32>,
    pub intrinsics: IntrinsicsChoice,
    pub missing: MissingNeighbour,
    /// Local cache folder for object-store locations (`None`: no cache, every read downloads).
    pub cache_dir: Option<PathBuf>,
    /// Own frames: an intrinsics file on local disk to use instead of `intrinsics.json`.
    pub intrinsics_file: Option<PathBuf>,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        DatasetOptions {
            kind: None,
            split: None,
            offsets: vec![0, -1, 1],
            intrinsics: IntrinsicsChoice::Monodepth2,
            missing: MissingNeighbour::Error,
            cache_dir: None,
            intrinsics_file: None,
        }
    }
}

impl DatasetOptions {
    fn check(&self) -> Result<()> {
        if self.offsets.is_empty() {
            return Err(DataError::Invalid("offsets must not be empty".into()));
        }
        if self.offsets.iter().collect::<HashSet<_>>().len() != self.offsets.len() {
            return Err(DataError::Invalid(format!(
                "offsets {:?} contain a duplicate",
                self.offsets
            )));
        }
        Ok(())
    }
}

/// Opens the dataset at `location` (a folder, `file://`, `s3://bucket/prefix` or
/// `memory://name/prefix`; see [`crate::source`]).
pub fn open_dataset(location: &str, options: &DatasetOptions) -> Result<Box<dyn Dataset>> {
    options.check()?;
    let source = open_source(location, options.cache_dir.as_deref())?;
    open_dataset_from(source, options)
}

/// Opens a dataset on an already opened source.
pub fn open_dataset_from(
    source: Arc<dyn Source>,
    options: &DatasetOptions,
) -> Result<Box<dyn Dataset>> {
    options.check()?;
    let kind = match options.kind {
        Some(k) => k,
        None => detect_kind(source.as_ref())?,
    };
    let ds = match kind {
        DatasetKind::KittiRaw => crate::raw::open(source, options)?,
        DatasetKind::KittiOdometry => crate::odometry::open(source, options)?,
        DatasetKind::OwnFrames => crate::own_frames::open(source, options)?,
    };
    Ok(Box::new(ds))
}

/// `YYYY_MM_DD`, KITTI Raw's date folders.
pub(crate) fn is_date_folder(name: &str) -> bool {
    let b = name.as_bytes();
    b.len() == 10
        && b.iter().enumerate().all(|(i, c)| {
            if i == 4 || i == 7 {
                *c == b'_'
            } else {
                c.is_ascii_digit()
            }
        })
}

/// Detects the kind from the root's listing: `sequences/` means Odometry, a date folder
/// (`2011_09_26`) means Raw, anything else non-empty is own frames.
pub fn detect_kind(source: &dyn Source) -> Result<DatasetKind> {
    let root = source.list_dir("")?;
    if root.dirs.iter().any(|d| d == "sequences") {
        Ok(DatasetKind::KittiOdometry)
    } else if root.dirs.iter().any(|d| is_date_folder(d)) {
        Ok(DatasetKind::KittiRaw)
    } else if !root.dirs.is_empty() || !root.files.is_empty() {
        Ok(DatasetKind::OwnFrames)
    } else {
        Err(DataError::Invalid(format!(
            "{}: empty or missing, no dataset found",
            source.location("")
        )))
    }
}

/// A snippet before the missing-frame policy: which of its frames is absent, if any.
pub(crate) struct Candidate {
    pub snippet: SnippetRef,
    /// Index into `snippet.frames` of the first frame that does not exist.
    pub missing: Option<usize>,
}

/// The index every kind builds; implements [`Dataset`].
pub struct IndexedDataset {
    kind: DatasetKind,
    source: Arc<dyn Source>,
    snippets: Vec<SnippetRef>,
    missing: Vec<Option<usize>>,
    skipped: usize,
    summary: String,
}

impl IndexedDataset {
    /// Applies the missing-frame policy to `candidates`. `summary` describes the selection
    /// (e.g. the split file).
    pub(crate) fn build(
        kind: DatasetKind,
        source: Arc<dyn Source>,
        candidates: Vec<Candidate>,
        policy: MissingNeighbour,
        summary: String,
    ) -> Self {
        let total = candidates.len();
        let mut snippets = Vec::with_capacity(total);
        let mut missing = Vec::with_capacity(total);
        for c in candidates {
            if policy == MissingNeighbour::Skip && c.missing.is_some() {
                continue;
            }
            snippets.push(c.snippet);
            missing.push(c.missing);
        }
        let skipped = total - snippets.len();
        if skipped > 0 {
            tracing::warn!(
                skipped,
                total,
                "{kind} dataset at {}: skipped snippets with a missing frame",
                source.location("")
            );
        }
        IndexedDataset {
            kind,
            source,
            snippets,
            missing,
            skipped,
            summary,
        }
    }

    /// The source the dataset reads from.
    pub fn source(&self) -> &Arc<dyn Source> {
        &self.source
    }
}

impl Dataset for IndexedDataset {
    fn len(&self) -> usize {
        self.snippets.len()
    }

    fn snippet(&self, index: usize) -> Result<SnippetRef> {
        let s = self.snippets.get(index).ok_or_else(|| {
            DataError::Invalid(format!(
                "snippet index {index} out of range (dataset has {})",
                self.snippets.len()
            ))
        })?;
        if let Some(j) = self.missing[index] {
            let f = &s.frames[j];
            return Err(DataError::MissingFrame {
                path: PathBuf::from(self.source.location(&f.key)),
                offset: f.offset,
                snippet: s.id.clone(),
            });
        }
        Ok(s.clone())
    }

    fn read(&self, key: &str) -> Result<Vec<u8>> {
        self.source.read(key)
    }

    fn describe(&self) -> String {
        format!(
            "{} at {}: {} snippets ({}), {} skipped for missing frames",
            self.kind,
            self.source.describe(),
            self.snippets.len(),
            self.summary,
            self.skipped
        )
    }

    fn skipped(&self) -> usize {
        self.skipped
    }

    fn kind(&self) -> DatasetKind {
        self.kind
    }
}

/// Frame files of one folder by frame number: names `<digits>.png|jpg|jpeg`. When a frame
/// exists in both formats, PNG (lossless, KITTI's original) wins.
pub(crate) fn frames_by_number(files: &[String]) -> std::collections::HashMap<i64, String> {
    let mut out: std::collections::HashMap<i64, String> = std::collections::HashMap::new();
    for name in files {
        let Some((stem, ext)) = name.rsplit_once('.') else {
            continue;
        };
        let ext = ext.to_ascii_lowercase();
        if !matches!(ext.as_str(), "png" | "jpg" | "jpeg")
            || stem.is_empty()
            || !stem.bytes().all(|b| b.is_ascii_digit())
        {
            continue;
        }
        let Ok(n) = stem.parse::<i64>() else { continue };
        match out.get(&n) {
            Some(existing) if existing.to_ascii_lowercase().ends_with(".png") => {}
            _ => {
                out.insert(n, name.clone());
            }
        }
    }
    out
}

/// Builds the frames of a snippet around target `frame` in a folder whose files are
/// `frames` (by number); `name` formats the file name of a missing frame (with the
/// target's extension) for the error message.
#[allow(clippy::too_many_arguments)] // one call site per KITTI kind; a struct would only rename them
pub(crate) fn kitti_candidate(
    id: String,
    dir: &str,
    frame: i64,
    offsets: &[i32],
    frames: &std::collections::HashMap<i64, String>,
    name: impl Fn(i64, &str) -> String,
    intrinsics: NormalisedIntrinsics,
    side: Side,
) -> Candidate {
    let ext = frames
        .get(&frame)
        .and_then(|n| n.rsplit_once('.').map(|(_, e)| e.to_string()))
        .unwrap_or_else(|| "png".to_string());
    let mut missing = None;
    let mut refs = Vec::with_capacity(offsets.len());
    for (j, &o) in offsets.iter().enumerate() {
        let n = frame + o as i64;
        let file = match frames.get(&n) {
            Some(f) => f.clone(),
            None => {
                missing.get_or_insert(j);
                name(n, &ext)
            }
        };
        refs.push(FrameRef {
            offset: o,
            key: crate::source::join_key(dir, &file),
        });
    }
    Candidate {
        snippet: SnippetRef {
            id,
            frames: refs,
            intrinsics,
            side,
        },
        missing,
    }
}
