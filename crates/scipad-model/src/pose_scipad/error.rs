//! Errors of the SCIPaD PoseNet: every one names the argument (and the shape) at fault, so a
//! caller can fix its input without reading the code.

use scipad_geometry::camera::CameraError;
use scipad_geometry::resize::ResizeError;
use thiserror::Error;

use crate::resnet::InputSizeError;

/// What can go wrong when building or running the SCIPaD PoseNet or one of its parts.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScipadPoseError {
    /// A CAFFE window must be odd (it has a centre pixel) and at least 1.
    #[error("CAFFE window must be an odd number >= 1, got {window}")]
    BadWindow {
        /// The window that was passed.
        window: usize,
    },
    /// The softmax temperature must be a finite positive number.
    #[error("CAFFE temperature must be finite and > 0, got {temperature}")]
    BadTemperature {
        /// The temperature that was passed.
        temperature: f64,
    },
    /// Two tensors that must have the same shape do not.
    #[error("`{left}` has shape {left_shape:?} but `{right}` has shape {right_shape:?}; they must match")]
    ShapeMismatch {
        /// Name of the first argument.
        left: &'static str,
        /// Its shape.
        left_shape: Vec<usize>,
        /// Name of the second argument.
        right: &'static str,
        /// Its shape.
        right_shape: Vec<usize>,
    },
    /// A tensor has a shape the network cannot take.
    #[error("`{name}` has shape {shape:?}; expected {expected}")]
    BadShape {
        /// Name of the argument.
        name: &'static str,
        /// Its shape.
        shape: Vec<usize>,
        /// What was expected, in words.
        expected: String,
    },
    /// A configuration that cannot be built.
    #[error("invalid ScipadPoseNetConfig: {0}")]
    BadConfig(String),
    /// An image the ResNet branches reject (size or channel count).
    #[error("SCIPaD PoseNet input: {0}")]
    Input(#[from] InputSizeError),
    /// The depth or intrinsics given for the point cloud do not fit.
    #[error("SCIPaD PoseNet point cloud: {0}")]
    Camera(#[from] CameraError),
    /// Resizing the point cloud to a feature level failed.
    #[error("SCIPaD PoseNet point cloud resize: {0}")]
    Resize(#[from] ResizeError),
}
