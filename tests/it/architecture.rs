//! tests: architecture
