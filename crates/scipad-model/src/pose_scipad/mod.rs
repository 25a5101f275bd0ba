//! The SCIPaD PoseNet (paper Sec. III, eq. 1-9; released code's `PoseNet`).
//!
//! ```text
//! frame0, source ──cat (temporal order)──> ResNet-18 (6 ch) ──> F_s at H/4..H/32 ─────┐
//! frame0 ──┐                                                                            │
//!          ├─ frozen ResNet-50 (each frame alone, inference mode) ─> CAFFE (9/5/3) ─┐  │
//! source ──┘                                      flow S_r, confidence C at H/4..H/16 │  │
//! depth0, inv_k ── back-project, resize (align-corners true) ── points P ─> PCA <─────┘  │
//!                                                                  F_p ─> HPEI <────────┘
//!                                                                 H/32 ─> decoder ─> pose
//! ```
//!
//! - [`caffe`]: the public CAFFE function (eq. 1-5), [`caffe::caffe`] / [`caffe::caffe_with`].
//! - [`frozen`]: the feature-flow backbone and how it is kept frozen.
//! - [`points`]: the point-cloud pyramid from DepthNet's depth.
//! - [`pca`]: positional clue aggregator (eq. 6-8).
//! - [`hpei`]: hierarchical positional embedding injector (eq. 9).
//! - [`decoder`]: the pose decoder (1x1 conv, pooling, MLP).
//! - [`net`]: [`ScipadPoseNetConfig`] (every Table V ablation, every released-code switch),
//!   [`ScipadPoseNet`], and the frame roles.

pub mod caffe;
pub mod decoder;
pub mod error;
pub mod frozen;
pub mod hpei;
pub mod net;
pub mod pca;
pub mod points;

pub use caffe::{caffe, caffe_with, CaffeOptions, FeatureFlow};
pub use error::ScipadPoseError;
pub use net::{
    Frame0Features, ScipadPoseDetails, ScipadPoseInput, ScipadPoseNet, ScipadPoseNetConfig,
    ScipadPoseOutput, SourceFrame, TableVAblation,
};
