//! Fuzz target `job_params`: bytes into `pointd_fuzz::job_params` (the service's entry points, default limits).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| pointd_fuzz::job_params(data));
