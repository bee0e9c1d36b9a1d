//! Fuzz target `front_configs`: see `ewam_fuzz::front_configs` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::front_configs(data);
});
