//! The self-supervised objective of Monodepth2 (the Monodepth2 row of SCIPaD's Table IV):
//! photometric reprojection error with SSIM, per-pixel minimum, auto-masking, and
//! edge-aware smoothness.
//!
//! - [`ssim`]: the per-pixel SSIM dissimilarity `clamp((1 − SSIM) / 2, 0, 1)`.
//! - [`photometric`]: the reprojection error `0.85 · SSIM-term + 0.15 · L1`, the per-pixel
//!   minimum over source frames and auto-masking.
//! - [`smoothness`]: edge-aware smoothness of mean-normalised disparity.
//! - [`loss`]: [`loss::MonodepthLossConfig`] and [`loss::MonodepthLossConfig::compute`], the
//!   whole objective over all scales from typed [`loss::LossInputs`].
//!
//! - [`multiframe`]: ManyDepth's consistency (motion) mask, the masks of the multi-frame
//!   reprojection and consistency terms, the consistency loss, the released auto-mask.
//! - [`triplet`]: TriDepth's triplet loss on decoder features across semantic boundaries.
//! - [`framework`]: [`framework::FrameworkLossConfig`], the teacher + student objective of
//!   ManyDepth / TriDepth / SCIPaD's release (presets for each) from typed inputs.
//!
//! Camera geometry, resizing and warping come from `scipad-geometry`.

use std::fmt;

use scipad_geometry::camera::CameraError;
use scipad_geometry::resize::ResizeError;

pub mod framework;
pub mod loss;
pub mod multiframe;
pub mod photometric;
pub mod smoothness;
pub mod ssim;
pub mod triplet;

/// Why the objective could not be evaluated.
#[derive(Debug, Clone, PartialEq)]
pub enum ObjectiveError {
    /// An input tensor has the wrong shape.
    Shape {
        /// The input, e.g. `"LossInputs.disparities[2]"`.
        field: String,
        /// The expected shape, in words.
        expected: String,
        /// The shape received.
        got: Vec<usize>,
    },
    /// A configuration value or a count of inputs is out of range.
    Invalid {
        /// The configuration key or input, e.g. `"MonodepthLossConfig.num_scales"`.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// The camera geometry rejected its inputs.
    Camera(CameraError),
    /// A resize was refused.
    Resize(ResizeError),
}

impl fmt::Display for ObjectiveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ObjectiveError::Shape {
                field,
                expected,
                got,
            } => write!(f, "{field}: expected shape {expected}, got {got:?}"),
            ObjectiveError::Invalid { field, message } => write!(f, "{field}: {message}"),
            ObjectiveError::Camera(e) => write!(f, "camera geometry: {e}"),
            ObjectiveError::Resize(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ObjectiveError {}

impl From<CameraError> for ObjectiveError {
    fn from(e: CameraError) -> Self {
        ObjectiveError::Camera(e)
    }
}

impl From<ResizeError> for ObjectiveError {
    fn from(e: ResizeError) -> Self {
        ObjectiveError::Resize(e)
    }
}

/// Checks that `got` equals `expected`, naming `field` otherwise.
pub(crate) fn expect_shape(
    field: impl Into<String>,
    expected: &[usize],
    got: &[usize],
) -> Result<(), ObjectiveError> {
    if expected == got {
        Ok(())
    } else {
        Err(ObjectiveError::Shape {
            field: field.into(),
            expected: format!("{expected:?}"),
            got: got.to_vec(),
        })
    }
}
