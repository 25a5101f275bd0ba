//! The depth hypotheses of ManyDepth's cost volume and the adaptive range they span.
//!
//! Sources (read, not copied): nianticlabs/manydepth `manydepth/networks/resnet_encoder.py`
//! (commit a36212b) and fengyi233/SCIPaD `networks/resnet_encoder.py` (commit 9d24467), and
//! both repositories' `trainer.py`.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// Number of depth hypotheses (ManyDepth `options.py:50-52`, `--num_depth_bins 96`; SCIPaD
/// `utils/config/defaults.py:59`, `stunet.num_depth_bins = 96`).
pub const NUM_DEPTH_BINS: usize = 96;

/// How the hypotheses are spread between the minimum and the maximum depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthBinning {
    /// Uniform in depth: ManyDepth's default (`options.py:43-49`, `default='linear'`) and the
    /// only mode SCIPaD's release has (`networks/resnet_encoder.py:113-115`).
    #[default]
    Linear,
    /// Uniform in inverse depth, still ordered from near to far (ManyDepth
    /// `resnet_encoder.py:138-141`, `--depth_binning inverse`).
    Inverse,
}

/// The `n` depth hypotheses between `min_depth` and `max_depth`, near to far.
///
/// Computed in f64 like ManyDepth's `np.linspace` (`resnet_encoder.py:139-144`) and then
/// rounded to f32 as its `.float()` does; SCIPaD's `torch.linspace` in float32 can differ in
/// the last bit.
pub fn depth_bins(min_depth: f64, max_depth: f64, n: usize, binning: DepthBinning) -> Vec<f32> {
    let linspace = |a: f64, b: f64| -> Vec<f64> {
        match n {
            0 => Vec::new(),
            1 => vec![a],
            _ => {
                let step = (b - a) / (n - 1) as f64;
                let mut v: Vec<f64> = (0..n).map(|i| a + i as f64 * step).collect();
                v[n - 1] = b; // np.linspace ends exactly on `stop`
                v
            }
        }
    };
    match binning {
        DepthBinning::Linear => linspace(min_depth, max_depth)
            .into_iter()
            .map(|d| d as f32)
            .collect(),
        DepthBinning::Inverse => linspace(1.0 / max_depth, 1.0 / min_depth)
            .into_iter()
            .rev()
            .map(|d| (1.0 / d) as f32)
            .collect(),
    }
}

/// Initial minimum of the adaptive range, metres (ManyDepth `trainer.py:66`; SCIPaD
/// `trainer.py:45`).
pub const INITIAL_MIN_DEPTH_BIN: f64 = 0.1;
/// Initial maximum of the adaptive range, metres (ManyDepth `trainer.py:67`; SCIPaD
/// `trainer.py:46`). The encoders' constructors say 20 m (`resnet_encoder.py:76`), but
/// training overwrites that with the tracker before the first forward pass.
pub const INITIAL_MAX_DEPTH_BIN: f64 = 10.0;
/// The teacher's minimum is widened by this factor (ManyDepth `trainer.py:403`).
pub const MIN_DEPTH_MARGIN: f64 = 0.9;
/// The teacher's maximum is widened by this factor (ManyDepth `trainer.py:404`).
pub const MAX_DEPTH_MARGIN: f64 = 1.1;
/// Weight of the old value in the running average (ManyDepth `trainer.py:406-407`).
pub const TRACKER_MOMENTUM: f64 = 0.99;

/// ManyDepth's adaptive depth range (`min_depth_tracker` / `max_depth_tracker`): the span of
/// the cost volume's hypotheses, following the single-frame teacher's predictions so that it
/// tracks the unknown scale of monocular training.
///
/// After each training step (while the teacher trains), [`Self::update`] takes the teacher's
/// full-resolution depth of that step: per image its minimum and maximum, averaged over the
/// batch, widened by ×0.9 / ×1.1 (the minimum never below the network's `min_depth`), and
/// blended in with a running average of 0.99 (`trainer.py:393-407`). The step uses the range
/// from before its own update. Saved with checkpoints (the released code stores it in
/// `encoder.pth` as `min_depth_bin` / `max_depth_bin`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthBinTracker {
    /// Current minimum hypothesis, metres.
    pub min_depth: f64,
    /// Current maximum hypothesis, metres.
    pub max_depth: f64,
}

impl Default for DepthBinTracker {
    fn default() -> Self {
        Self {
            min_depth: INITIAL_MIN_DEPTH_BIN,
            max_depth: INITIAL_MAX_DEPTH_BIN,
        }
    }
}

impl DepthBinTracker {
    /// Blends in one step's teacher range.
    ///
    /// `teacher_min` / `teacher_max`: the batch mean of each image's minimum / maximum
    /// teacher depth (metres); `floor`: the depth network's `min_depth` (0.1 m), the lowest
    /// the widened minimum may go.
    pub fn update(&mut self, teacher_min: f64, teacher_max: f64, floor: f64) {
        let min_depth = floor.max(teacher_min * MIN_DEPTH_MARGIN);
        let max_depth = teacher_max * MAX_DEPTH_MARGIN;
        self.max_depth = self.max_depth * TRACKER_MOMENTUM + max_depth * (1.0 - TRACKER_MOMENTUM);
        self.min_depth = self.min_depth * TRACKER_MOMENTUM + min_depth * (1.0 - TRACKER_MOMENTUM);
    }

    /// [`Self::update`] from the teacher's full-resolution scale-0 depth of this step,
    /// `[B, 1, H, W]` (read back to the host in one transfer).
    pub fn update_from_teacher(&mut self, teacher_depth: Tensor<4>, floor: f64) {
        let (min, max) = depth_range(teacher_depth);
        self.update(min, max, floor);
    }

    /// The hypotheses for the current range.
    pub fn bins(&self, n: usize, binning: DepthBinning) -> Vec<f32> {
        depth_bins(self.min_depth, self.max_depth, n, binning)
    }
}

/// The batch means of each image's minimum and maximum depth, as ManyDepth reduces the
/// teacher's depth (`trainer.py:396-400`: min over width, then height, mean over the batch).
///
/// # Shapes
/// - `depth`: `[B, C, H, W]` (C = 1)
pub fn depth_range(depth: Tensor<4>) -> (f64, f64) {
    let [b, c, h, w] = depth.dims();
    let flat = depth.detach().reshape([b, c * h * w]);
    let min = flat.clone().min_dim(1).mean(); // [1]
    let max = flat.max_dim(1).mean(); // [1]
    let v: Vec<f32> = Tensor::cat(vec![min, max], 0)
        .into_data()
        .iter::<f32>()
        .collect();
    (v[0] as f64, v[1] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_bins_span_the_range_evenly() {
        let bins = depth_bins(0.1, 10.0, 96, DepthBinning::Linear);
        assert_eq!(bins.len(), 96);
        assert_eq!(bins[0], 0.1);
        assert_eq!(bins[95], 10.0);
        // step (10 - 0.1) / 95
        assert!((bins[1] - (0.1 + 9.9 / 95.0) as f32).abs() < 1e-7);
        assert!((bins[50] - (0.1 + 50.0 * 9.9 / 95.0) as f32).abs() < 1e-6);
    }

    #[test]
    fn inverse_bins_are_even_in_inverse_depth_and_ordered_near_to_far() {
        let bins = depth_bins(1.0, 4.0, 4, DepthBinning::Inverse);
        // 1 / linspace(0.25, 1, 4) reversed = 1 / [1, 0.75, 0.5, 0.25]
        let expected = [1.0f32, 1.0 / 0.75, 2.0, 4.0];
        for (b, e) in bins.iter().zip(expected) {
            assert!((b - e).abs() < 1e-6, "{bins:?}");
        }
    }

    #[test]
    fn tracker_starts_at_the_released_range_and_follows_the_teacher() {
        let mut t = DepthBinTracker::default();
        assert_eq!((t.min_depth, t.max_depth), (0.1, 10.0));
        // Teacher range 2..50 m: widened to 1.8..55, blended 1 %.
        t.update(2.0, 50.0, 0.1);
        assert!(
            (t.min_depth - (0.1 * 0.99 + 1.8 * 0.01)).abs() < 1e-12,
            "{t:?}"
        );
        assert!(
            (t.max_depth - (10.0 * 0.99 + 55.0 * 0.01)).abs() < 1e-12,
            "{t:?}"
        );
        // A teacher minimum of 0.1 m widens to 0.09 m, below the floor: the floor is used.
        let mut t = DepthBinTracker::default();
        t.update(0.1, 10.0 / 1.1, 0.1);
        assert!((t.min_depth - 0.1).abs() < 1e-12, "{t:?}");
        assert!((t.max_depth - 10.0).abs() < 1e-12, "{t:?}");
        // Many steps of a constant teacher converge to its widened range.
        let mut t = DepthBinTracker::default();
        for _ in 0..5000 {
            t.update(1.0, 20.0, 0.1);
        }
        assert!(
            (t.min_depth - 0.9).abs() < 1e-9 && (t.max_depth - 22.0).abs() < 1e-9,
            "{t:?}"
        );
        let bins = t.bins(3, DepthBinning::Linear);
        assert!((bins[1] - 11.45).abs() < 1e-4, "{bins:?}");
    }

    #[test]
    fn teacher_range_is_the_batch_mean_of_per_image_extremes() {
        use burn::tensor::{Device, TensorData};
        let device = Device::flex();
        // Image 0 spans 1..4 m, image 1 spans 3..10 m: means 2 and 7.
        let depth = Tensor::<4>::from_data(
            TensorData::new(
                vec![1.0f32, 4.0, 2.0, 3.0, 10.0, 3.0, 5.0, 4.0],
                [2, 1, 2, 2],
            ),
            &device,
        );
        assert_eq!(depth_range(depth.clone()), (2.0, 7.0));
        let mut t = DepthBinTracker::default();
        t.update_from_teacher(depth, 0.1);
        assert!((t.min_depth - (0.099 + 0.018)).abs() < 1e-9, "{t:?}");
        assert!((t.max_depth - (9.9 + 0.077)).abs() < 1e-9, "{t:?}");
    }
}
