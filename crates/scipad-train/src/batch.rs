//! Batches: samples from the data layer stacked into host buffers, then into tensors.
//!
//! [`HostBatch`] is plain memory (what loader threads, and later shared-memory decode
//! workers, produce); [`HostBatch::to_device`] makes the one copy into the backend.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;
use scipad_data::resize::resize_lanczos3;
use scipad_data::snippet::{Sample, SnippetLoader};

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
        })
    }

    /// Copies the batch onto `device`.
    pub fn to_device(&self, device: &Device) -> Batch {
        let image =
            |v: &Vec<f32>| Tensor::<4>::from_data(TensorData::new(v.clone(), self.shape), device);
        let [b, _, h, w] = self.shape;
        let frames: Vec<Tensor<4>> = self.frames.iter().map(image).collect();
        let target = self.offsets.iter().position(|&o| o == 0).unwrap_or(0);
        let target_pyramid = (!self.target_pyramid.is_empty()).then(|| {
            let mut levels = vec![frames[target].clone()];
            for (i, v) in self.target_pyramid.iter().enumerate() {
                let sc = i + 1;
                levels.push(Tensor::from_data(
                    TensorData::new(v.clone(), [b, 3, h >> sc, w >> sc]),
                    device,
                ));
            }
            levels
        });
        Batch {
            offsets: self.offsets.clone(),
            frames,
            frames_aug: self.frames_aug.iter().map(image).collect(),
            target_pyramid,
            k: Tensor::from_data(TensorData::new(self.k.clone(), [b, 4, 4]), device),
            inv_k: Tensor::from_data(TensorData::new(self.inv_k.clone(), [b, 4, 4]), device),
        }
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

/// Loads the batches of a list of index groups on background threads, `prefetch` ahead of
/// the consumer (a slow trainer blocks the loader rather than piling up batches).
pub struct Prefetcher {
    rx: Receiver<Result<HostBatch>>,
    handle: Option<JoinHandle<()>>,
}

impl Prefetcher {
    /// Starts loading `groups` (one `Vec` of dataset indices per batch) with `threads` rayon
    /// threads (0 = all cores).
    pub fn start(
        loader: Arc<SnippetLoader>,
        groups: Vec<Vec<usize>>,
        threads: usize,
        prefetch: usize,
    ) -> Result<Self> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("scipad-loader-{i}"))
            .build()
            .map_err(|e| TrainError::Runtime(format!("cannot start loader threads: {e}")))?;
        let (tx, rx) = sync_channel(prefetch.max(1));
        let handle = std::thread::Builder::new()
            .name("scipad-prefetch".into())
            .spawn(move || {
                for group in groups {
                    let batch = pool.install(|| {
                        group
                            .par_iter()
                            .map(|&i| loader.load(i).map_err(TrainError::from))
                            .collect::<Result<Vec<_>>>()
                            .and_then(|samples| HostBatch::from_samples(&samples))
                    });
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        return; // consumer gone, or the error is delivered: stop.
                    }
                }
            })
            .map_err(|e| TrainError::Runtime(format!("cannot start the prefetch thread: {e}")))?;
        Ok(Prefetcher {
            rx,
            handle: Some(handle),
        })
    }

    /// The next batch, `None` when all groups were delivered.
    pub fn next_batch(&mut self) -> Option<Result<HostBatch>> {
        self.rx.recv().ok()
    }
}

impl Drop for Prefetcher {
    fn drop(&mut self) {
        // Dropping the receiver makes the thread's next send fail, so it ends.
        let (_tx, rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.rx, rx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
