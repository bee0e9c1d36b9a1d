//! Shared test set-up: one GPU context per test binary.
//!
//! Without an adapter a GPU test is skipped with a message, except when
//! `CI=true`, where it fails: CI must never pass by skipping.
#![allow(dead_code)]

use std::sync::OnceLock;

use ewam::kernels::rng::SplitMix64;
use ewam::Context;

static CTX: OnceLock<Result<Context, String>> = OnceLock::new();

/// The shared context, or `None` (test skipped) when no adapter exists and
/// CI is not set.
pub fn ctx() -> Option<&'static Context> {
    let r = CTX.get_or_init(|| Context::new().map_err(|e| e.to_string()));
    match r {
        Ok(c) => Some(c),
        Err(e) => {
            if std::env::var("CI")
                .map(|v| v == "true" || v == "1")
                .unwrap_or(false)
            {
                panic!("CI=true but no GPU adapter could be created: {e}");
            }
            eprintln!("skipping GPU test: {e}");
            None
        }
    }
}

/// Seeded uniform data in [-1, 1).
pub fn rand(rng: &mut SplitMix64, n: usize) -> Vec<f32> {
    rng.uniform_f32(n, -1.0, 1.0)
}

/// Assert that `r` is an error whose message mentions every needle (the
/// kernel, the argument, the limit...).
pub fn expect_err<T>(r: Result<T, ewam::Error>, needle: &[&str]) {
    match r {
        Ok(_) => panic!("expected an error mentioning {needle:?}"),
        Err(e) => {
            let s = e.to_string();
            for n in needle {
                assert!(s.contains(n), "error {s:?} should mention {n:?}");
            }
        }
    }
}
