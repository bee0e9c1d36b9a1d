//! Fuzz target `observation`: see `ewam_fuzz::observation` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::observation(data);
});
