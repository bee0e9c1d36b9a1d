//! The Wan2.2 VAE fixtures (`tests/fixtures/wan_vae`, written by
//! `tools/wan_vae_fixtures.py`; see its README): their names, directories
//! and the tolerance every VAE test holds against diffusers.

use std::path::{Path, PathBuf};

/// The fixture checkpoints.
pub const CASES: &[&str] = &["a", "b"];

/// SPEC section 11's tolerance of the f32 path against diffusers (rel-L2).
pub const TOL: f64 = 1e-4;

/// `tests/fixtures/wan_vae/CASE`.
pub fn case_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/wan_vae")
        .join(case)
}
