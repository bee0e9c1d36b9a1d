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

/// An f16 result of fixture `case` against diffusers' float32 `want[what]`:
/// within the policy's f16 tolerance ([`ewam::models::ewam::call::F16_REL_L2`]), printed.
pub fn assert_f16(case: &str, what: &str, got: &[f32], want: &ewam::files::arrays::Arrays) {
    let tol = ewam::models::ewam::call::F16_REL_L2;
    let e = ewam::kernels::tolerance::rel_l2(got, want[what].as_f32().unwrap());
    println!("{case}  f16 {what:12} rel L2 vs diffusers {e:.2e} (tolerance {tol:e})");
    assert!(e < tol, "{case}: f16 {what} rel L2 {e:.3e} over {tol:e}");
}

/// A GPU result of fixture `case` against diffusers' `want[what]`: the
/// shape `shape` exactly and rel-L2 within [`TOL`]; printed; the error.
pub fn check_f32(
    case: &str,
    what: &str,
    got: &[f32],
    shape: &[usize],
    want: &ewam::files::arrays::Arrays,
) -> f64 {
    let x = want
        .get(what)
        .unwrap_or_else(|| panic!("expected.safetensors has no `{what}`"));
    assert_eq!(x.shape, shape, "{case}: shape of {what}");
    let e = ewam::kernels::tolerance::rel_l2(got, x.as_f32().expect("F32"));
    println!("{case}  gpu {what:16} {shape:?}  rel L2 vs diffusers {e:.2e}");
    assert!(e < TOL, "{case}: {what} rel L2 {e:.3e} over {TOL:e}");
    e
}
