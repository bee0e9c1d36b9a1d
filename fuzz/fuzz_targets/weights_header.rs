//! Fuzz target `weights_header`: see `ewam_fuzz::weights_header` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::weights_header(data);
});
