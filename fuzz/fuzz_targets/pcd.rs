//! Fuzz target `pcd`: bytes into `pointd_fuzz::pcd` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::pcd(data));
