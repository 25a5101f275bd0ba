//! What a decoder needs to load snippets exactly as the trainer would in-process.
//!
//! The pool hands a [`DecodeConfig`] to each decoder it spawns as one JSON argument;
//! sidecars read it from a file. Both ends compute [`DecodeConfig::digest`], and the pool
//! refuses a decoder whose digest or dataset length differ from its own.

use std::path::PathBuf;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use scipad_data::dataset::{
    open_dataset, Dataset, DatasetKind, DatasetOptions, IntrinsicsChoice, MissingNeighbour,
};
use scipad_data::snippet::{SnippetLoader, SnippetOptions};

use crate::error::{DecodeError, Result};
use crate::layout::{Element, Layout};

/// Dataset kind, as in `[data] kind` of the training configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum KindConfig {
    /// Detect from the folder's contents.
    #[default]
    Auto,
    Raw,
    Odometry,
    Frames,
}

/// Which intrinsics snippets carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum IntrinsicsConfig {
    #[default]
    Monodepth2,
    Calibration,
}

/// The dataset and sample options of a decoder (`DatasetOptions` + `SnippetOptions` of the
/// data layer, in a form that crosses a process boundary).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecodeConfig {
    /// Dataset location (folder, `file://`, `s3://…`).
    pub data: String,
    #[serde(default)]
    pub kind: KindConfig,
    /// Split file on local disk; `None`: every frame with all neighbours.
    #[serde(default)]
    pub split: Option<PathBuf>,
    #[serde(default = "default_offsets")]
    pub offsets: Vec<i32>,
    #[serde(default)]
    pub intrinsics: IntrinsicsConfig,
    /// Drop snippets with a missing neighbour at open (default: error when loaded).
    #[serde(default)]
    pub skip_missing: bool,
    #[serde(default)]
    pub cache_dir: Option<PathBuf>,
    #[serde(default)]
    pub intrinsics_file: Option<PathBuf>,
    /// Training size.
    pub height: u32,
    pub width: u32,
    /// Flip and colour jitter (training).
    #[serde(default = "yes")]
    pub augment: bool,
    /// The run seed: with the snippet index it fixes the augmentation.
    #[serde(default)]
    pub seed: u64,
    /// Also send the un-augmented target at scales 1..=3 (Lanczos, as `HostBatch` builds it).
    #[serde(default = "yes")]
    pub pyramid: bool,
    /// Put a checksum of the payload in every header (costs a pass over the bytes).
    #[serde(default)]
    pub checksum: bool,
    /// Element type of the planes in shared memory: `f32`, or `u8` (a quarter of the
    /// bytes; the trainer converts while copying, with the same result).
    #[serde(default)]
    pub payload: Element,
    /// Also send the target's semantic labels (`SnippetLoader::with_labels`).
    #[serde(default)]
    pub labels: bool,
}

fn default_offsets() -> Vec<i32> {
    vec![0, -1, 1]
}

fn yes() -> bool {
    true
}

impl DecodeConfig {
    /// Defaults for `data` at `height x width` (offsets `[0, -1, 1]`, Monodepth2 K, augment,
    /// seed 0, pyramid on, no checksum).
    pub fn new(data: impl Into<String>, height: u32, width: u32) -> Self {
        DecodeConfig {
            data: data.into(),
            kind: KindConfig::Auto,
            split: None,
            offsets: default_offsets(),
            intrinsics: IntrinsicsConfig::Monodepth2,
            skip_missing: false,
            cache_dir: None,
            intrinsics_file: None,
            height,
            width,
            augment: true,
            seed: 0,
            pyramid: true,
            checksum: false,
            payload: Element::F32,
            labels: false,
        }
    }

    /// The configuration under which a decoder loads what
    /// `SnippetLoader::new(open_dataset(data, dataset), snippet)` loads in-process (every
    /// option carried over, so the two cannot drift apart), with the target pyramid and an
    /// f32 payload; `labels` as `SnippetLoader::with_labels`.
    pub fn from_options(
        data: impl Into<String>,
        dataset: &DatasetOptions,
        snippet: &SnippetOptions,
        labels: bool,
    ) -> Self {
        DecodeConfig {
            data: data.into(),
            kind: match dataset.kind {
                None => KindConfig::Auto,
                Some(DatasetKind::KittiRaw) => KindConfig::Raw,
                Some(DatasetKind::KittiOdometry) => KindConfig::Odometry,
                Some(DatasetKind::OwnFrames) => KindConfig::Frames,
            },
            split: dataset.split.clone(),
            offsets: dataset.offsets.clone(),
            intrinsics: match dataset.intrinsics {
                IntrinsicsChoice::Monodepth2 => IntrinsicsConfig::Monodepth2,
                IntrinsicsChoice::Calibration => IntrinsicsConfig::Calibration,
            },
            skip_missing: matches!(dataset.missing, MissingNeighbour::Skip),
            cache_dir: dataset.cache_dir.clone(),
            intrinsics_file: dataset.intrinsics_file.clone(),
            height: snippet.height,
            width: snippet.width,
            augment: snippet.augment,
            seed: snippet.seed,
            pyramid: true,
            checksum: false,
            payload: Element::F32,
            labels,
        }
    }

    pub fn dataset_options(&self) -> DatasetOptions {
        DatasetOptions {
            kind: match self.kind {
                KindConfig::Auto => None,
                KindConfig::Raw => Some(DatasetKind::KittiRaw),
                KindConfig::Odometry => Some(DatasetKind::KittiOdometry),
                KindConfig::Frames => Some(DatasetKind::OwnFrames),
            },
            split: self.split.clone(),
            offsets: self.offsets.clone(),
            intrinsics: match self.intrinsics {
                IntrinsicsConfig::Monodepth2 => IntrinsicsChoice::Monodepth2,
                IntrinsicsConfig::Calibration => IntrinsicsChoice::Calibration,
            },
            missing: if self.skip_missing {
                MissingNeighbour::Skip
            } else {
                MissingNeighbour::Error
            },
            cache_dir: self.cache_dir.clone(),
            intrinsics_file: self.intrinsics_file.clone(),
        }
    }

    pub fn snippet_options(&self) -> SnippetOptions {
        SnippetOptions {
            height: self.height,
            width: self.width,
            augment: self.augment,
            seed: self.seed,
        }
    }

    /// Checks sizes (the pyramid needs `height` and `width` divisible by 8).
    pub fn check(&self) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(DecodeError::Config(format!(
                "training size {}x{} must be positive",
                self.height, self.width
            )));
        }
        if self.pyramid && (!self.height.is_multiple_of(8) || !self.width.is_multiple_of(8)) {
            return Err(DecodeError::Config(format!(
                "the target pyramid needs a training size divisible by 8, got {}x{}",
                self.height, self.width
            )));
        }
        if self.offsets.is_empty() || self.offsets.len() > crate::wire::MAX_FRAMES {
            return Err(DecodeError::Config(format!(
                "1 to {} offsets, got {:?}",
                crate::wire::MAX_FRAMES,
                self.offsets
            )));
        }
        Ok(())
    }

    /// The payload layout every sample of this configuration has.
    pub fn layout(&self) -> Layout {
        Layout::new(
            self.offsets.len(),
            self.height as usize,
            self.width as usize,
            self.pyramid,
        )
        .with_element(self.payload)
        .with_labels(self.labels)
    }

    /// Opens the dataset and builds the loader the trainer would build in-process.
    pub fn open_loader(&self) -> Result<SnippetLoader> {
        self.check()?;
        let dataset: Arc<dyn Dataset> =
            Arc::from(open_dataset(&self.data, &self.dataset_options())?);
        Ok(SnippetLoader::new(dataset, self.snippet_options())?.with_labels(self.labels))
    }

    /// 64-bit FNV-1a of everything that changes a sample's bytes (not the data location or
    /// the cache folder, which may be mounted elsewhere for a sidecar).
    pub fn digest(&self) -> u64 {
        let mut c = self.clone();
        c.data = String::new();
        c.cache_dir = None;
        c.checksum = false;
        let json = serde_json::to_string(&c).expect("a DecodeConfig serialises");
        fnv1a(json.as_bytes())
    }
}

pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
