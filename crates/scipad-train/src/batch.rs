//! Batches: samples from the data layer stacked into host buffers, then into tensors.
//!
//! [`HostBatch`] is plain memory, built by loader threads ([`HostBatch::from_samples`]) or
//! out of the decode workers' shared memory ([`HostBatch::from_shared`], the one copy);
//! [`HostBatch::into_device`] hands its buffers to the backend without another host copy
//! (flex takes them as they are; a GPU backend uploads them).

use burn::tensor::{Device, Tensor, TensorData};
use scipad_data::resize::resize_lanczos3;
use scipad_data::snippet::Sample;
use scipad_decode::SharedSample;

use crate::error::{Result, TrainError};

/// Scales of the target pyramid (0 = full resolution), as Monodepth2's four.
pub const PYRAMID_SCALES: usize = 4;

/// A batch in host memory, frames planar f32 in [0, 1].
#[derive(Debug, Clone)]
pub struct HostBatch {
    /// Dataset indices of the snippets, in batch order.
    pub indices: Vec<usize>,
    /// Frame offsets (target first), e.g. `[0, -1, 1]`.
    pub offsets: Vec<i32>,
    /// `[batch, 3, H, W]`
    pub shape: [usize; 4],
    /// Per offset, the un-augmented frames (for the loss), `[batch, 3, H, W]` flattened.
    pub frames: Vec<Vec<f32>>,
    /// Per offset, the colour-augmented frames (for the networks).
    pub frames_aug: Vec<Vec<f32>>,
    /// The un-augmented target at scales 1, 2, 3 (`[batch, 3, H / 2^s, W / 2^s]`), each
    /// Lanczos-resized from the previous scale as Monodepth2's loader does with PIL: what the
    /// smoothness term's edge weights see. Empty: the objective resizes bilinearly instead.
    pub target_pyramid: Vec<Vec<f32>>,
    /// Intrinsics at the training size, `[batch, 4, 4]` flattened.
    pub k: Vec<f32>,
    /// Their inverses.
    pub inv_k: Vec<f32>,
    /// The target's semantic class ids as f32, `[batch, 1, H, W]` flattened (TriDepth's
    /// triplet loss); `None` when the samples carry none.
    pub labels: Option<Vec<f32>>,
}

/// A batch on a device.
#[derive(Debug, Clone)]
pub struct Batch {
    pub offsets: Vec<i32>,
    /// Per offset `[B, 3, H, W]`, un-augmented: what the loss compares.
    pub frames: Vec<Tensor<4>>,
    /// Per offset `[B, 3, H, W]`, colour-augmented: what the networks see.
    pub frames_aug: Vec<Tensor<4>>,
    /// The un-augmented target at scales 0..=3 (`None` if the host batch had no pyramid).
    pub target_pyramid: Option<Vec<Tensor<4>>>,
    /// `[B, 4, 4]`
    pub k: Tensor<3>,
    /// `[B, 4, 4]`
    pub inv_k: Tensor<3>,
    /// `[B, 1, H, W]` class ids of the target (see [`HostBatch::labels`]).
    pub labels: Option<Tensor<4>>,
}

impl HostBatch {
    /// Stacks samples that share offsets and size.
    ///
    /// # Errors
    /// Samples with different offsets or sizes, or a singular K (naming the snippet).
    pub fn from_samples(samples: &[Sample]) -> Result<Self> {
        let first = samples
            .first()
            .ok_or_else(|| TrainError::Batch("a batch needs at least one sample".into()))?;
        let (h, w) = first.size();
        let (h, w) = (h as usize, w as usize);
        let offsets = first.offsets.clone();
        let plane = 3 * h * w;
        let n = samples.len();
        let mut frames = vec![vec![0f32; n * plane]; offsets.len()];
        let mut frames_aug = vec![vec![0f32; n * plane]; offsets.len()];
        let target = offsets.iter().position(|&o| o == 0).unwrap_or(0);
        let mut target_pyramid: Vec<Vec<f32>> = (1..PYRAMID_SCALES)
            .map(|sc| vec![0f32; n * 3 * (h >> sc) * (w >> sc)])
            .collect();
        let mut k = Vec::with_capacity(16 * n);
        let mut inv_k = Vec::with_capacity(16 * n);
        let mut labels = first.labels.as_ref().map(|_| Vec::with_capacity(n * h * w));
        for (b, s) in samples.iter().enumerate() {
            if s.offsets != offsets || s.size() != first.size() {
                return Err(TrainError::Batch(format!(
                    "snippet {} has offsets {:?} and size {:?}, the batch has {:?} and {:?}",
                    s.id,
                    s.offsets,
                    s.size(),
                    offsets,
                    first.size()
                )));
            }
            for f in 0..offsets.len() {
                s.frames[f].write_chw_f32(&mut frames[f][b * plane..(b + 1) * plane]);
                s.frames_aug[f].write_chw_f32(&mut frames_aug[f][b * plane..(b + 1) * plane]);
            }
            let mut level = s.frames[target].clone();
            for (i, out) in target_pyramid.iter_mut().enumerate() {
                let sc = i + 1;
                let (hs, ws) = (h >> sc, w >> sc);
                level = resize_lanczos3(&level, ws as u32, hs as u32)?;
                level.write_chw_f32(&mut out[b * 3 * hs * ws..(b + 1) * 3 * hs * ws]);
            }
            let inv = invert_4x4(&s.k).ok_or_else(|| {
                TrainError::Batch(format!("snippet {}: K {:?} is singular", s.id, s.k))
            })?;
            k.extend(s.k.iter().flatten());
            inv_k.extend(inv.iter().flatten());
            match (&mut labels, &s.labels) {
                (Some(out), Some(map)) if map.data.len() == h * w => {
                    out.extend(map.data.iter().map(|&c| c as f32));
                }
                (None, None) => {}
                _ => {
                    return Err(TrainError::Batch(format!(
                        "snippet {}: {} while the batch's first snippet {} {}",
                        s.id,
                        match &s.labels {
                            Some(m) => format!("labels of {}x{}", m.width, m.height),
                            None => "no labels".into(),
                        },
                        first.id,
                        if first.labels.is_some() {
                            format!("has labels of the training size {w}x{h}")
                        } else {
                            "has none".into()
                        }
                    )))
                }
            }
        }
        Ok(HostBatch {
            indices: samples.iter().map(|s| s.index).collect(),
            offsets,
            shape: [n, 3, h, w],
            frames,
            frames_aug,
            target_pyramid,
            k,
            inv_k,
            labels,
        })
    }

    /// Stacks decoded snippets from shared memory, in the order given: each plane is copied
    /// once, straight from shared memory into the batch buffer (a u8 payload converted to
    /// f32 on the way, with the arithmetic of [`HostBatch::from_samples`], so both give the
    /// same bits); K is inverted as there.
    ///
    /// # Errors
    /// Samples of different layouts or offsets, or a singular K (naming the snippet).
    pub fn from_shared(samples: &[SharedSample]) -> Result<Self> {
        let first = samples
            .first()
            .ok_or_else(|| TrainError::Batch("a batch needs at least one sample".into()))?;
        let mut builder = SharedBatchBuilder::new(first, samples.len());
        for s in samples {
            builder.push(s)?;
        }
        builder.finish()
    }

    /// Copies the batch onto `device` (a host copy, then [`HostBatch::into_device`]).
    pub fn to_device(&self, device: &Device) -> Batch {
        self.clone().into_device(device)
    }

    /// Moves the batch onto `device`: the buffers become the tensors' data, with no host
    /// copy on the CPU backends.
    pub fn into_device(self, device: &Device) -> Batch {
        let shape = self.shape;
        let [b, _, h, w] = shape;
        let image = |v: Vec<f32>| Tensor::<4>::from_data(TensorData::new(v, shape), device);
        let frames: Vec<Tensor<4>> = self.frames.into_iter().map(image).collect();
        let target = self.offsets.iter().position(|&o| o == 0).unwrap_or(0);
        let target_pyramid = (!self.target_pyramid.is_empty()).then(|| {
            let mut levels = vec![frames[target].clone()];
            for (i, v) in self.target_pyramid.into_iter().enumerate() {
                let sc = i + 1;
                levels.push(Tensor::from_data(
                    TensorData::new(v, [b, 3, h >> sc, w >> sc]),
                    device,
                ));
            }
            levels
        });
        Batch {
            offsets: self.offsets,
            frames,
            frames_aug: self.frames_aug.into_iter().map(image).collect(),
            target_pyramid,
            k: Tensor::from_data(TensorData::new(self.k, [b, 4, 4]), device),
            inv_k: Tensor::from_data(TensorData::new(self.inv_k, [b, 4, 4]), device),
            labels: self
                .labels
                .map(|v| Tensor::from_data(TensorData::new(v, [b, 1, h, w]), device)),
        }
    }
}

/// A host batch on its way to a device: [`Trainer::gradients`](crate::trainer::Trainer::gradients)
/// takes either a borrowed batch (copied, e.g. a benchmark's batch used again) or an owned
/// one (moved: the training loop's).
pub trait IntoDeviceBatch {
    fn into_device_batch(self, device: &Device) -> Batch;
}

impl IntoDeviceBatch for HostBatch {
    fn into_device_batch(self, device: &Device) -> Batch {
        self.into_device(device)
    }
}

/// Already on the device (tests and benchmarks that build batches there).
impl IntoDeviceBatch for Batch {
    fn into_device_batch(self, _device: &Device) -> Batch {
        self
    }
}

impl IntoDeviceBatch for &HostBatch {
    fn into_device_batch(self, device: &Device) -> Batch {
        self.to_device(device)
    }
}

/// Builds a [`HostBatch`] one shared sample at a time, so each sample's chunk can go back
/// to its decoder right after its copy.
pub struct SharedBatchBuilder {
    batch: HostBatch,
    layout: scipad_decode::Layout,
    pushed: usize,
}

impl SharedBatchBuilder {
    /// Buffers for `n` samples of `first`'s layout and offsets.
    pub fn new(first: &SharedSample, n: usize) -> Self {
        let layout = *first.layout();
        let (h, w) = (layout.height, layout.width);
        let plane = layout.frame_len();
        let nf = layout.n_frames;
        let target_pyramid = if layout.pyramid {
            (1..PYRAMID_SCALES)
                .map(|sc| vec![0f32; n * 3 * (h >> sc) * (w >> sc)])
                .collect()
        } else {
            Vec::new()
        };
        SharedBatchBuilder {
            batch: HostBatch {
                indices: Vec::with_capacity(n),
                offsets: first.offsets().to_vec(),
                shape: [n, 3, h, w],
                frames: vec![vec![0f32; n * plane]; nf],
                frames_aug: vec![vec![0f32; n * plane]; nf],
                target_pyramid,
                k: Vec::with_capacity(16 * n),
                inv_k: Vec::with_capacity(16 * n),
                labels: layout.labels.then(|| vec![0f32; n * h * w]),
            },
            layout,
            pushed: 0,
        }
    }

    /// Copies `s` into the next batch position.
    ///
    /// # Errors
    /// Another layout or offsets than the first sample's, more samples than planned, a
    /// singular K.
    pub fn push(&mut self, s: &SharedSample) -> Result<()> {
        let b = self.pushed;
        let n = self.batch.shape[0];
        if b >= n {
            return Err(TrainError::Batch(format!(
                "snippet {}: the batch holds {n} snippets",
                s.index()
            )));
        }
        if *s.layout() != self.layout || s.offsets() != &self.batch.offsets[..] {
            return Err(TrainError::Batch(format!(
                "snippet {} has layout {:?} and offsets {:?}, the batch {:?} and {:?}",
                s.index(),
                s.layout(),
                s.offsets(),
                self.layout,
                self.batch.offsets
            )));
        }
        let plane = self.layout.frame_len();
        let dst = b * plane..(b + 1) * plane;
        for f in 0..self.layout.n_frames {
            s.frame(f)
                .copy_to_f32(&mut self.batch.frames[f][dst.clone()]);
            s.frame_aug(f)
                .copy_to_f32(&mut self.batch.frames_aug[f][dst.clone()]);
        }
        for (i, out) in self.batch.target_pyramid.iter_mut().enumerate() {
            let level = s.pyramid_level(i + 1).expect("the layout has a pyramid");
            let len = level.len();
            level.copy_to_f32(&mut out[b * len..(b + 1) * len]);
        }
        let k = s.k();
        let inv = invert_4x4(&k).ok_or_else(|| {
            TrainError::Batch(format!("snippet {}: K {:?} is singular", s.index(), k))
        })?;
        self.batch.k.extend(k.iter().flatten());
        self.batch.inv_k.extend(inv.iter().flatten());
        if let Some(labels) = &mut self.batch.labels {
            let plane = s.labels().expect("the layout has labels");
            let len = plane.len();
            plane.copy_labels_to_f32(&mut labels[b * len..(b + 1) * len]);
        }
        self.batch.indices.push(s.index());
        self.pushed += 1;
        Ok(())
    }

    /// The batch, once every planned sample was pushed.
    ///
    /// # Errors
    /// Fewer samples than planned.
    pub fn finish(self) -> Result<HostBatch> {
        if self.pushed != self.batch.shape[0] {
            return Err(TrainError::Batch(format!(
                "the batch got {} of its {} snippets",
                self.pushed, self.batch.shape[0]
            )));
        }
        Ok(self.batch)
    }
}

/// A deterministic batch of `b` 3-frame snippets for benchmarks and backend comparisons:
/// smooth colour patterns plus noise, the sources shifted by ±2 px, Monodepth2's K at this
/// size. A step's cost does not depend on the pixel values.
pub fn synthetic_batch(b: usize, h: usize, w: usize) -> HostBatch {
    let plane = 3 * h * w;
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut rand = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let frame = |shift: f32, rand: &mut dyn FnMut() -> f32| -> Vec<f32> {
        let mut v = vec![0f32; b * plane];
        for (i, x) in v.iter_mut().enumerate() {
            let px = (i % w) as f32 + shift;
            let py = ((i / w) % h) as f32;
            *x = (0.5 + 0.3 * (px * 0.07).sin() * (py * 0.05).cos() + 0.1 * rand()).clamp(0.0, 1.0);
        }
        v
    };
    let frames: Vec<Vec<f32>> = [0.0, -2.0, 2.0]
        .iter()
        .map(|&s| frame(s, &mut rand))
        .collect();
    let (fx, fy, cx, cy) = (
        0.58 * w as f32,
        1.92 * h as f32,
        0.5 * w as f32,
        0.5 * h as f32,
    );
    let k = [
        [fx, 0.0, cx, 0.0],
        [0.0, fy, cy, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let inv = invert_4x4(&k).expect("K is invertible");
    HostBatch {
        indices: (0..b).collect(),
        offsets: vec![0, -1, 1],
        shape: [b, 3, h, w],
        frames_aug: frames.clone(),
        target_pyramid: Vec::new(), // the objective resizes: same cost order, no Lanczos on the host
        frames,
        k: (0..b)
            .flat_map(|_| k.iter().flatten().copied().collect::<Vec<_>>())
            .collect(),
        inv_k: (0..b)
            .flat_map(|_| inv.iter().flatten().copied().collect::<Vec<_>>())
            .collect(),
        labels: None,
    }
}

/// Inverse of a 4×4 matrix by Gauss-Jordan elimination in f64 (`None` if singular).
pub fn invert_4x4(m: &[[f32; 4]; 4]) -> Option<[[f32; 4]; 4]> {
    let mut a = [[0f64; 8]; 4];
    for r in 0..4 {
        for c in 0..4 {
            a[r][c] = m[r][c] as f64;
        }
        a[r][4 + r] = 1.0;
    }
    for col in 0..4 {
        let pivot = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        let p = a[col][col];
        for v in &mut a[col] {
            *v /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                let pivot_row = a[col];
                for (v, pv) in a[r].iter_mut().zip(pivot_row) {
                    *v -= f * pv;
                }
            }
        }
    }
    let mut out = [[0f32; 4]; 4];
    for r in 0..4 {
        for c in 0..4 {
            out[r][c] = a[r][4 + c] as f32;
        }
    }
    Some(out)
}
