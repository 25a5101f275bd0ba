//! KITTI Raw / Odometry / own-video readers, training snippets, resizing and augmentation.
//!
//! Readers (`calib`, `velodyne`, `depth_png`, `split`, `raw`, `odometry`, `own_frames`,
//! `source`) turn files in the real KITTI layouts into typed values; the frame pipeline
//! (`decode`, `resize`, `augment`, `snippet`) turns a dataset item into a training sample.
//! Every failure is a [`DataError`] that names the file, and the line or key where it has one.

pub mod error;
pub use error::{DataError, Result};

// Readers (files -> typed values).
pub mod calib;
pub mod dataset;
pub mod depth_png;
pub mod odometry;
pub mod own_frames;
pub mod raw;
pub mod source;
pub mod split;
pub mod velodyne;

// Frame pipeline (dataset item -> training sample).
pub mod augment;
pub mod decode;
pub mod labels;
pub mod resize;
pub mod snippet;
