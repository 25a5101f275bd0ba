//! The payload of one sample in shared memory: planar, laid out so the trainer copies each
//! plane straight into its batch buffer. Elements are either f32 in [0, 1] (what
//! `transforms.ToTensor()` gives) or the u8 pixel values (a quarter of the bytes; the trainer
//! converts `v as f32 / 255.0` during its one copy, the same arithmetic, so the batch has the
//! same bits either way).
//!
//! # Layout (elements, row-major, no padding)
//! ```text
//! frames      [n_frames, 3, H, W]   un-augmented (flipped if drawn): the loss's frames
//! frames_aug  [n_frames, 3, H, W]   colour-jittered: the networks' input
//! pyramid     [3, H/2, W/2] [3, H/4, W/4] [3, H/8, W/8]   (only with `pyramid`)
//! labels      [1, H, W]             the target's class ids, as numbers (only with `labels`)
//! ```
//! Frame `f` is offset `offsets[f]` (target first). The pyramid is the un-augmented target
//! Lanczos-resized level by level from u8, exactly as `scipad_train::batch::HostBatch::
//! from_samples` builds it.

use scipad_data::snippet::Sample;
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// The element type of the payload's planes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Element {
    /// f32 in [0, 1].
    #[default]
    F32,
    /// The u8 pixel values; the receiver divides by 255.
    U8,
}

impl Element {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Element::F32 => 4,
            Element::U8 => 1,
        }
    }
}

/// Scales of the target pyramid after scale 0 (Monodepth2's scales 1, 2, 3).
pub const PYRAMID_LEVELS: usize = 3;

/// Sizes and offsets (in f32 elements) of a sample's planes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub n_frames: usize,
    pub height: usize,
    pub width: usize,
    pub pyramid: bool,
    pub element: Element,
    /// A plane of the target's semantic class ids at the end (the id itself in either
    /// element type, not divided by 255).
    pub labels: bool,
}

impl Layout {
    /// An f32 layout.
    pub fn new(n_frames: usize, height: usize, width: usize, pyramid: bool) -> Self {
        Layout {
            n_frames,
            height,
            width,
            pyramid,
            element: Element::F32,
            labels: false,
        }
    }

    /// The same planes, with or without the labels plane.
    pub fn with_labels(self, labels: bool) -> Self {
        Layout { labels, ..self }
    }

    /// The same planes with elements of type `element`.
    pub fn with_element(self, element: Element) -> Self {
        Layout { element, ..self }
    }

    /// `3 * H * W`: one frame.
    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }

    /// `(height, width)` of pyramid level `s` in 1..=3.
    pub fn level_size(&self, s: usize) -> (usize, usize) {
        (self.height >> s, self.width >> s)
    }

    /// Elements of frame `f` (un-augmented).
    pub fn frame_range(&self, f: usize) -> std::ops::Range<usize> {
        f * self.frame_len()..(f + 1) * self.frame_len()
    }

    /// Elements of augmented frame `f`.
    pub fn frame_aug_range(&self, f: usize) -> std::ops::Range<usize> {
        let base = self.n_frames * self.frame_len();
        base + f * self.frame_len()..base + (f + 1) * self.frame_len()
    }

    /// Elements of pyramid level `s` (1..=3); empty without a pyramid.
    pub fn level_range(&self, s: usize) -> std::ops::Range<usize> {
        if !self.pyramid {
            return 0..0;
        }
        let mut start = 2 * self.n_frames * self.frame_len();
        for l in 1..s {
            let (h, w) = self.level_size(l);
            start += 3 * h * w;
        }
        let (h, w) = self.level_size(s);
        start..start + 3 * h * w
    }

    /// Elements of the labels plane; empty without labels.
    pub fn label_range(&self) -> std::ops::Range<usize> {
        let start = self.images_len();
        if self.labels {
            start..start + self.height * self.width
        } else {
            start..start
        }
    }

    /// Elements of the image planes (frames and pyramid).
    fn images_len(&self) -> usize {
        if self.pyramid {
            self.level_range(PYRAMID_LEVELS).end
        } else {
            2 * self.n_frames * self.frame_len()
        }
    }

    /// Total elements.
    pub fn len(&self) -> usize {
        self.label_range().end
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total bytes.
    pub fn bytes(&self) -> usize {
        self.element.size() * self.len()
    }

    /// Writes `sample` as f32 planes into `out` (length [`Layout::len`]) whatever
    /// `self.element` is: every element is written, as the decoder writes it into shared
    /// memory.
    ///
    /// # Errors
    /// A sample of another size or frame count, or a failed pyramid resize.
    pub fn write(&self, sample: &Sample, out: &mut [f32]) -> Result<()> {
        // Safety: MaybeUninit<f32> has f32's layout, and only initialised values are written.
        let out = unsafe { &mut *(out as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]) };
        crate::decoder::write_planes(self, sample, out)
    }

    /// `sample` as f32 planes in this layout, in a new buffer.
    pub fn to_vec(&self, sample: &Sample) -> Result<Vec<f32>> {
        let mut out = vec![0f32; self.len()];
        self.write(sample, &mut out)?;
        Ok(out)
    }
}
