//! Fuzz target `inputs_file`: see `ewam_fuzz::inputs_file` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::inputs_file(data);
});
