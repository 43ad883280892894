//! Downsampling: voxel grid (Open3D `voxel_down_sample` semantics) and friends.
