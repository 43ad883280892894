//! Fuzz target `image`: bytes into `pointd_fuzz::image` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::image(data));
