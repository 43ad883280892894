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
mod algo_ground_raster;
mod algo_iss;
mod algo_mesh;
mod algo_register;
mod algo_segment;
mod algo_simulate;
mod algo_smooth;
mod algo_stereo;
mod algo_utm;
mod alloc;
mod architecture;
mod cli_client;
mod cli_inputs;
mod cli_jobs;
mod cli_progress;
mod cli_recovery;
mod cli_shell;
mod common;
mod fuzz_regressions;
mod http_api;
mod http_auth;
mod http_catalogue;
mod http_change;
mod http_contract;
mod http_cors;
mod http_events;
mod http_health;
mod http_images;
mod http_jobs;
mod http_quota;
mod http_register;
mod http_simulate;
mod io_formats;
mod io_ply;
mod io_stream;
mod io_text;
mod openapi;
mod registry;
mod tiled;
mod walkthrough;
mod worker;
