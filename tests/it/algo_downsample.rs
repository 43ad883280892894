//! tests: algo_downsample
