//! tests: algo_features
