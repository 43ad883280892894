//! Fuzz target `las`: bytes into `pointd_fuzz::las` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::las(data));
