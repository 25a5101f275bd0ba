//! Shared samples → the fields of `scipad_train::batch::HostBatch`, with one copy out of
//! shared memory.
//!
//! Wiring into the trainer (the only step left there):
//! ```text
//! let parts = HostBatchParts::from_shared(&samples)?;   // copy 1: shm -> host buffers
//! drop(samples);                                          // chunks go back to the decoders
//! let inv_k = parts.k.chunks(16).map(|k| invert_4x4(k as [[f32;4];4])) ...;  // as from_samples
//! HostBatch { indices, offsets, shape, frames, frames_aug, target_pyramid, k, inv_k }
//! ```
//! `frames[f]`, `frames_aug[f]` and `target_pyramid[s-1]` are the same bytes
//! `HostBatch::from_samples` builds from the in-process `Sample`s (checked by the tests).

use crate::error::{DecodeError, Result};
use crate::layout::PYRAMID_LEVELS;
use crate::pool::SharedSample;

/// `HostBatch` without `inv_k` (the trainer inverts K as `from_samples` does, in f64).
#[derive(Debug, Clone, PartialEq)]
pub struct HostBatchParts {
    /// Dataset indices, in batch order.
    pub indices: Vec<usize>,
    /// Frame offsets, target first.
    pub offsets: Vec<i32>,
    /// `[batch, 3, H, W]`
    pub shape: [usize; 4],
    /// Per offset, the un-augmented frames `[batch, 3, H, W]` flattened.
    pub frames: Vec<Vec<f32>>,
    /// Per offset, the colour-augmented frames.
    pub frames_aug: Vec<Vec<f32>>,
    /// The un-augmented target at scales 1, 2, 3 (`[batch, 3, H/2^s, W/2^s]`); empty when the
    /// decoders run without a pyramid.
    pub target_pyramid: Vec<Vec<f32>>,
    /// `[batch, 4, 4]` flattened, row-major.
    pub k: Vec<f32>,
}

impl HostBatchParts {
    /// Stacks samples of one layout (the order of `samples` is the batch order).
    pub fn from_shared(samples: &[SharedSample]) -> Result<Self> {
        let first = samples
            .first()
            .ok_or_else(|| DecodeError::Config("a batch needs at least one sample".into()))?;
        let layout = *first.layout();
        let n = samples.len();
        let plane = layout.frame_len();
        let nf = layout.n_frames;
        let mut frames = vec![vec![0f32; n * plane]; nf];
        let mut frames_aug = vec![vec![0f32; n * plane]; nf];
        let mut target_pyramid: Vec<Vec<f32>> = if layout.pyramid {
            (1..=PYRAMID_LEVELS)
                .map(|s| vec![0f32; n * layout.level_range(s).len()])
                .collect()
        } else {
            Vec::new()
        };
        let mut k = Vec::with_capacity(16 * n);
        for (b, s) in samples.iter().enumerate() {
            if *s.layout() != layout || s.offsets() != first.offsets() {
                return Err(DecodeError::Config(format!(
                    "snippet {} has layout {:?} and offsets {:?}, the batch {:?} and {:?}",
                    s.index(),
                    s.layout(),
                    s.offsets(),
                    layout,
                    first.offsets()
                )));
            }
            for f in 0..nf {
                frames[f][b * plane..(b + 1) * plane].copy_from_slice(s.frame(f));
                frames_aug[f][b * plane..(b + 1) * plane].copy_from_slice(s.frame_aug(f));
            }
            for (i, out) in target_pyramid.iter_mut().enumerate() {
                let level = s.pyramid_level(i + 1).expect("layout has a pyramid");
                out[b * level.len()..(b + 1) * level.len()].copy_from_slice(level);
            }
            k.extend(s.k().iter().flatten());
        }
        Ok(HostBatchParts {
            indices: samples.iter().map(|s| s.index()).collect(),
            offsets: first.offsets().to_vec(),
            shape: [n, 3, layout.height, layout.width],
            frames,
            frames_aug,
            target_pyramid,
            k,
        })
    }
}
