//! The `pointd` binary: `serve`, `run`, `openapi`, `bench`.
fn main() {}
