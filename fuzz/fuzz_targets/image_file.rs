//! Fuzz target `image_file`: see `ewam_fuzz::image_file` (fuzz/src/lib.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ewam_fuzz::image_file(data);
});
