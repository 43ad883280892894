//! Integration tests: one binary, one module per area.
mod algo_downsample;
mod algo_filter;
mod algo_segment;
mod algo_features;
mod algo_ground;
mod architecture;
mod common;
mod ply;
