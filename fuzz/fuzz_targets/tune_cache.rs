//! Fuzz target `tune_cache`: see `ewam_fuzz::tune_cache` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::tune_cache(data);
});
