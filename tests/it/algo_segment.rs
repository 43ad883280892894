//! tests: algo_segment
