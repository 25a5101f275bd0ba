//! The SCIPaD networks in burn: DepthNet, ManyDepth's multi-frame DepthNet, SCIPaD PoseNet,
//! baseline PoseNet.
//!
//! Networks only: camera geometry and resizing live in `scipad-geometry`, losses in
//! `scipad-objective`. Every network is a `#[derive(Module)]` struct built from a
//! `#[derive(Config)]`, generic over the backend through burn's run-time device.

pub mod depth_decoder;
pub mod depth_net;
pub mod manydepth;
pub mod params;
pub mod pose_baseline;
pub mod pose_decoder;
pub mod pose_scipad;
pub mod precision;
pub mod pretrained;
pub mod resnet;
pub mod sync_bn;
