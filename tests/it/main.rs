//! Integration tests: one binary, one module per area.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[global_allocator]
static ALLOCATOR: alloc::Counting = alloc::Counting;

mod algo_change;
mod algo_depth;
mod algo_downsample;
mod algo_features;
mod algo_filter;
mod algo_fpfh;
mod algo_ground;
mod algo_mesh;
mod algo_segment;
mod algo_simulate;
mod algo_smooth;
mod algo_stereo;
mod algo_utm;
mod alloc;
mod api;
mod architecture;
mod catalogue_api;
mod change;
mod common;
mod formats;
mod health;
mod images;
mod jobs;
mod openapi;
mod ply;
mod recovery;
mod simulate;
mod walkthrough;
mod worker;
