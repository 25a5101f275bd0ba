//! SCIPaD PoseNet (module being written)
