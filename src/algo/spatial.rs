//! Spatial indexing shared by all algorithms: kd-trees (kiddo ImmutableKdTree) and voxel hashing.
