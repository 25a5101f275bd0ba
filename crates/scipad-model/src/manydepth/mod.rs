//! ManyDepth's multi-frame depth network (Watson et al., CVPR 2021), the depth network of
//! the TriDepth framework SCIPaD reports its depth results in (paper, Sec. IV-A; Table IV).
//!
//! - [`bins`]: the depth hypotheses (96, linear in depth as released) and
//!   [`bins::DepthBinTracker`], the adaptive range that follows the single-frame teacher.
//! - [`cost_volume`]: the matching cost of the current H/4 features against warped lookup
//!   features, its confidence mask and matching depth.
//! - [`net`]: [`ManyDepthNet`], ResNet-18 + cost volume + Monodepth2 decoder.
//!
//! The single-frame teacher is the existing [`crate::depth_net::DepthNet`]; the losses that
//! tie the two together (consistency mask and loss, multi-frame reprojection, TriDepth's
//! triplet loss) live in `scipad-objective`.

use crate::resnet::InputSizeError;
use scipad_geometry::camera::CameraError;

pub mod bins;
pub mod cost_volume;
pub mod net;

pub use bins::{depth_bins, DepthBinTracker, DepthBinning, NUM_DEPTH_BINS};
pub use cost_volume::{build_cost_volume, CostVolume, Lookup};
pub use net::{LookupFrame, ManyDepthInput, ManyDepthNet, ManyDepthNetConfig, ManyDepthOutput};

/// Why the multi-frame network could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ManyDepthError {
    /// The encoder rejected the image.
    #[error(transparent)]
    Input(#[from] InputSizeError),
    /// An input tensor has the wrong shape.
    #[error("{field}: expected shape {expected}, got {got:?}")]
    Shape {
        /// The input, e.g. `"ManyDepthInput.lookups[0].image"`.
        field: String,
        /// The expected shape, in words.
        expected: String,
        /// The shape received.
        got: Vec<usize>,
    },
    /// A value out of range.
    #[error("{0}")]
    Invalid(String),
    /// The camera layers rejected their inputs.
    #[error("cost volume geometry: {0}")]
    Camera(CameraError),
}
