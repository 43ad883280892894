//! tests: ply
