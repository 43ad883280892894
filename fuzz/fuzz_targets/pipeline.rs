//! Fuzz target `pipeline`: bytes into `pointd_fuzz::pipeline` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::pipeline(data));
