//! Training samples: a snippet of frames (target 0 and its neighbours) read from a
//! [`Dataset`], decoded, resized to the training resolution and augmented, with the
//! intrinsics at that resolution.
//!
//! # Pipeline per frame ([`prepare_frame`])
//! bytes -> [`decode_rgb8`] -> Lanczos resize to `width x height` -> horizontal flip (when
//! drawn) = `frames[i]` -> colour jitter (when drawn) = `frames_aug[i]`. The loss uses
//! `frames`, the networks `frames_aug`, as in Monodepth2. One flip and one jitter draw
//! apply to all frames of a snippet, and the draw depends on `(seed, index)` only
//! ([`crate::augment::sample_rng`]), so a sample is the same bytes on every run, worker or
//! loading order.
//!
//! # Intrinsics
//! The dataset gives intrinsics as fractions of the image size (Monodepth2's normalised
//! K, e.g. fx = 0.58, fy = 1.92, cx = cy = 0.5). At the training size `W x H`:
//! `fx*W, fy*H, cx*W, cy*H`, in Monodepth2's 4x4 layout
//! `[[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]]` (row-major: `k[row][col]`).
//! A horizontal flip mirrors the principal point: `cx' = W - 1 - cx`. The flip moves pixel
//! column `x` to `W - 1 - x`, and the warp (`scipad-geometry`) puts pixel centres at integer
//! coordinates, so that is the mirror of the camera the geometry uses. (`W - cx`, exact only
//! for continuous coordinates where column `i` spans `[i, i + 1)`, left every flipped sample's
//! principal point 1 px off: on the synthetic set the true depth and motion then explain a
//! flipped snippet 3% worse than the same snippet unflipped, see scipad-train's
//! tests/depth_signal.rs. Monodepth2 keeps K unchanged when it flips, which is off by
//! 1 px the same way for `cx = W / 2`.)
//!
//! # Missing neighbours
//! The dataset decides which frames a snippet has ([`Dataset::snippet`]); a frame that
//! cannot be read is an error naming its key (never a panic, never a silent substitute).

use std::path::Path;
use std::sync::Arc;

use crate::augment::{self, AugmentConfig, AugmentDraw, JitterParams};
use crate::dataset::{Dataset, NormalisedIntrinsics};
use crate::decode::{decode_rgb8, Rgb8Image};
use crate::error::{DataError, Result};
use crate::labels::{decode_label_png, label_key, LabelMap};
use crate::resize::LanczosResizer;

/// How [`SnippetLoader`] builds samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnippetOptions {
    /// Training height in pixels (192).
    pub height: u32,
    /// Training width in pixels (640).
    pub width: u32,
    /// Draw flip and colour jitter (training); `false` gives plain resized frames.
    pub augment: bool,
    /// The seed that, with the sample index, fixes every random choice.
    pub seed: u64,
}

impl Default for SnippetOptions {
    fn default() -> Self {
        SnippetOptions {
            height: 192,
            width: 640,
            augment: true,
            seed: 0,
        }
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The dataset index it was loaded from.
    pub index: usize,
    /// The snippet's id from the dataset (e.g. `2011_09_26/2011_09_26_drive_0002_sync 69 l`).
    pub id: String,
    /// Frame offsets relative to the target (e.g. `[0, -1, 1]`), in the order of `frames`.
    pub offsets: Vec<i32>,
    /// Resized (and flipped, if drawn) frames without colour jitter: for the loss.
    pub frames: Vec<Rgb8Image>,
    /// The same frames with the colour jitter applied: for the networks. Equal to
    /// `frames` when jitter was not drawn.
    pub frames_aug: Vec<Rgb8Image>,
    /// Intrinsics at the training size, Monodepth2's 4x4 K, `k[row][col]`.
    pub k: [[f32; 4]; 4],
    pub flipped: bool,
    pub jitter: Option<JitterParams>,
    /// The target frame's semantic labels at the training size, flipped with it
    /// ([`SnippetLoader::with_labels`]; `None` without).
    pub labels: Option<LabelMap>,
}

/// Planar float copies of a sample's frames, what `transforms.ToTensor()` gives:
/// values `v / 255` in [0, 1].
///
/// # Shapes
/// `frames` and `frames_aug`: `[n_frames, 3, height, width]`, row-major, flattened.
#[derive(Debug, Clone, PartialEq)]
pub struct ChwFrames {
    pub frames: Vec<f32>,
    pub frames_aug: Vec<f32>,
    /// `[n_frames, 3, height, width]`
    pub shape: [usize; 4],
}

impl Sample {
    /// Both frame sets as `[n, 3, H, W]` f32 in [0, 1] (see [`ChwFrames`]).
    pub fn to_chw_f32(&self) -> ChwFrames {
        let (h, w) = match self.frames.first() {
            Some(f) => (f.height as usize, f.width as usize),
            None => (0, 0),
        };
        let shape = [self.frames.len(), 3, h, w];
        ChwFrames {
            frames: stack_chw_f32(&self.frames),
            frames_aug: stack_chw_f32(&self.frames_aug),
            shape,
        }
    }

    /// The training height and width of the frames.
    pub fn size(&self) -> (u32, u32) {
        self.frames
            .first()
            .map(|f| (f.height, f.width))
            .unwrap_or((0, 0))
    }
}

impl Rgb8Image {
    /// HWC u8 -> CHW f32 `v / 255` into `out` (length `3 * height * width`), as
    /// `transforms.ToTensor()` does.
    ///
    /// # Shapes
    /// `self.data`: `[H, W, 3]` -> `out`: `[3, H, W]`.
    pub fn write_chw_f32(&self, out: &mut [f32]) {
        let plane = self.width as usize * self.height as usize;
        assert_eq!(
            out.len(),
            3 * plane,
            "write_chw_f32: output length must be 3*H*W"
        );
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, px) in self.data.chunks_exact(3).enumerate() {
            r[i] = px[0] as f32 / 255.0;
            g[i] = px[1] as f32 / 255.0;
            b[i] = px[2] as f32 / 255.0;
        }
    }

    /// [`Rgb8Image::write_chw_f32`] into a new buffer of shape `[3, H, W]`.
    pub fn to_chw_f32(&self) -> Vec<f32> {
        let mut out = vec![0f32; self.data.len()];
        self.write_chw_f32(&mut out);
        out
    }
}

/// Frames of one size stacked as `[n, 3, H, W]` f32.
fn stack_chw_f32(frames: &[Rgb8Image]) -> Vec<f32> {
    let per = frames.first().map(|f| f.data.len()).unwrap_or(0);
    let mut out = vec![0f32; per * frames.len()];
    for (f, chunk) in frames.iter().zip(out.chunks_exact_mut(per.max(1))) {
        f.write_chw_f32(chunk);
    }
    out
}

/// Monodepth2's 4x4 K at `width x height` from normalised intrinsics, with the principal
/// point mirrored (`cx' = W - 1 - cx`, pixel centres at integers) when `flipped`.
pub fn scaled_k(
    intr: &NormalisedIntrinsics,
    width: u32,
    height: u32,
    flipped: bool,
) -> [[f32; 4]; 4] {
    let (w, h) = (width as f64, height as f64);
    let fx = intr.fx * w;
    let fy = intr.fy * h;
    let mut cx = intr.cx * w;
    let cy = intr.cy * h;
    if flipped {
        cx = w - 1.0 - cx;
    }
    [
        [fx as f32, 0.0, cx as f32, 0.0],
        [0.0, fy as f32, cy as f32, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// One frame through the pipeline: decode, resize, flip, jitter. Returns
/// `(plain, augmented)`; `augmented` is a copy of `plain` when `draw.jitter` is `None`.
/// `name` is the file or key of `bytes`, for error messages.
pub fn prepare_frame(
    bytes: &[u8],
    name: &Path,
    resizer: &mut LanczosResizer,
    width: u32,
    height: u32,
    draw: &AugmentDraw,
) -> Result<(Rgb8Image, Rgb8Image)> {
    let (plain, aug, _) = prepare_frame_sized(bytes, name, resizer, width, height, draw)?;
    Ok((plain, aug))
}

/// [`prepare_frame`], also returning the decoded frame's `(width, height)`.
fn prepare_frame_sized(
    bytes: &[u8],
    name: &Path,
    resizer: &mut LanczosResizer,
    width: u32,
    height: u32,
    draw: &AugmentDraw,
) -> Result<(Rgb8Image, Rgb8Image, (u32, u32))> {
    let decoded = decode_rgb8(bytes, name)?;
    let size = (decoded.width, decoded.height);
    let mut plain = resizer
        .resize(&decoded, width, height)
        .map_err(|e| match e {
            DataError::Invalid(m) => DataError::image(name, m),
            other => other,
        })?;
    if draw.flip {
        plain = plain.flipped_horizontally();
    }
    let aug = match &draw.jitter {
        Some(params) => augment::apply_jitter(&plain, params),
        None => plain.clone(),
    };
    Ok((plain, aug, size))
}

/// Builds [`Sample`]s from a dataset. `load` takes `&self` and is safe to call from many
/// threads at once (each call has its own resizer and random stream).
pub struct SnippetLoader {
    dataset: Arc<dyn Dataset>,
    options: SnippetOptions,
    augment_config: AugmentConfig,
    labels: bool,
}

impl SnippetLoader {
    /// A loader with Monodepth2's augmentation ranges ([`AugmentConfig::default`]).
    pub fn new(dataset: Arc<dyn Dataset>, options: SnippetOptions) -> Result<Self> {
        if options.width == 0 || options.height == 0 {
            return Err(DataError::Invalid(format!(
                "training size must be positive, got {}x{}",
                options.height, options.width
            )));
        }
        Ok(SnippetLoader {
            dataset,
            options,
            augment_config: AugmentConfig::default(),
            labels: false,
        })
    }

    /// Also loads the target frame's semantic labels (see [`crate::labels`]): a missing or
    /// bad label file is then an error naming it.
    pub fn with_labels(mut self, labels: bool) -> Self {
        self.labels = labels;
        self
    }

    /// Whether samples carry labels.
    pub fn loads_labels(&self) -> bool {
        self.labels
    }

    /// Replaces the augmentation ranges and probabilities.
    pub fn with_augment_config(mut self, config: AugmentConfig) -> Self {
        self.augment_config = config;
        self
    }

    pub fn options(&self) -> &SnippetOptions {
        &self.options
    }

    pub fn dataset(&self) -> &Arc<dyn Dataset> {
        &self.dataset
    }

    /// Number of samples (the dataset's number of snippets).
    pub fn len(&self) -> usize {
        self.dataset.len()
    }

    pub fn is_empty(&self) -> bool {
        self.dataset.len() == 0
    }

    /// The augmentation drawn for sample `index` (no flip, no jitter when `augment` is off).
    pub fn draw(&self, index: usize) -> AugmentDraw {
        if !self.options.augment {
            return AugmentDraw {
                flip: false,
                jitter: None,
            };
        }
        let mut rng = augment::sample_rng(self.options.seed, index as u64);
        augment::draw_augmentation(&self.augment_config, &mut rng)
    }

    /// Loads sample `index`: every frame of the snippet, resized and augmented.
    pub fn load(&self, index: usize) -> Result<Sample> {
        let n = self.dataset.len();
        if index >= n {
            return Err(DataError::Invalid(format!(
                "sample index {index} out of range for {} ({n} samples)",
                self.dataset.describe()
            )));
        }
        let snippet = self.dataset.snippet(index)?;
        let draw = self.draw(index);
        let (w, h) = (self.options.width, self.options.height);
        let mut resizer = LanczosResizer::new();
        let mut offsets = Vec::with_capacity(snippet.frames.len());
        let mut frames = Vec::with_capacity(snippet.frames.len());
        let mut frames_aug = Vec::with_capacity(snippet.frames.len());
        let mut labels = None;
        for frame in &snippet.frames {
            let bytes = self.dataset.read(&frame.key)?;
            let (plain, aug, size) =
                prepare_frame_sized(&bytes, Path::new(&frame.key), &mut resizer, w, h, &draw)?;
            if self.labels && frame.offset == 0 {
                labels = Some(self.load_labels(&frame.key, size, (w, h), draw.flip)?);
            }
            offsets.push(frame.offset);
            frames.push(plain);
            frames_aug.push(aug);
        }
        Ok(Sample {
            index,
            id: snippet.id.clone(),
            offsets,
            frames,
            frames_aug,
            k: scaled_k(&snippet.intrinsics, w, h, draw.flip),
            flipped: draw.flip,
            jitter: draw.jitter,
            labels,
        })
    }

    /// The labels of the frame at `frame_key` (decoded size `frame_size`), resized to
    /// `size` and flipped when the sample is.
    fn load_labels(
        &self,
        frame_key: &str,
        frame_size: (u32, u32),
        size: (u32, u32),
        flip: bool,
    ) -> Result<LabelMap> {
        let key = label_key(frame_key).ok_or_else(|| {
            DataError::Invalid(format!(
                "semantic labels: `{frame_key}` is not a KITTI Raw frame key \
                 (`<drive>/image_0X/data/<frame>`); labels are read for that layout only"
            ))
        })?;
        let map = decode_label_png(&self.dataset.read(&key)?, Path::new(&key))?;
        if (map.width, map.height) != frame_size {
            return Err(DataError::image(
                key,
                format!(
                    "label map is {}x{} but its frame {frame_key} is {}x{}",
                    map.width, map.height, frame_size.0, frame_size.1
                ),
            ));
        }
        let map = map.resized_nearest(size.0, size.1);
        Ok(if flip {
            map.flipped_horizontally()
        } else {
            map
        })
    }
}
