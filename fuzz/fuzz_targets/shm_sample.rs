#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| descrl_fuzz_harness::run("shm_sample", data));
