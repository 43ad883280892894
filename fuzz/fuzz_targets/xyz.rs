//! Fuzz target `xyz`: bytes into `pointd_fuzz::xyz` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::xyz(data));
