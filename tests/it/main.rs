//! Integration tests: one binary, one module per area.
#![allow(clippy::unwrap_used, clippy::expect_used)]
mod algo_downsample;
mod algo_features;
mod algo_filter;
mod algo_ground;
mod algo_mesh;
mod algo_segment;
mod algo_stereo;
mod api;
mod architecture;
mod common;
mod jobs;
mod openapi;
mod ply;
mod recovery;
mod walkthrough;
mod worker;
