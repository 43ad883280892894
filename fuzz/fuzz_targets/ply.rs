//! Fuzz target `ply`: bytes into `pointd_fuzz::ply` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::ply(data));
