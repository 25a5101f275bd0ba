#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| scipad_fuzz::odometry_eval(data));
