//! tests: algo_filter
