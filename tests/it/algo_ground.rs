//! tests: algo_ground
