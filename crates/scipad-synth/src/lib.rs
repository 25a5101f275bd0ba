//! Renderer for a synthetic dataset in the KITTI Raw and Odometry layouts.
