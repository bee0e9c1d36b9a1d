//! Shared test plumbing, one module for every test binary (and
//! `benches/serve_load.rs`, through a `#[path]` attribute), by job:
//!
//! - [`gpu`]: the shared GPU context, [`ctx`], that every GPU test starts
//!   with, and the f16 context of the precision tests;
//! - [`cli`]: the `ewam` binary run as a command, expected to succeed or to
//!   fail with a message;
//! - [`attention`]: the attention kernel tests' scenarios and comparison;
//! - [`gemm`]: the GEMM kernel tests' cases and comparison;
//! - [`data`]: seeded data and error assertions of the kernel tests;
//! - [`files`]: reference fixtures, scratch directories, safetensors edits;
//! - [`qwen3vl`]: the Qwen3-VL fixtures, their tensors, rel-L2 with the
//!   worst element;
//! - [`wan_vae`]: the Wan2.2 VAE fixtures' names, directories and tolerance;
//! - [`serve`]: the `ewam serve` process, an openpi-protocol client,
//!   observations with their expected replies, and pixel observations'
//!   images and named errors.
//!
//! Skips: without an adapter (or another prerequisite), a test prints one
//! line naming itself and the reason and returns, except when `CI=true` (or
//! `CI=1`), where it fails with that reason: CI must never pass by skipping.
//!
//! Each integration test binary compiles this module on its own and uses
//! only part of it, hence the `dead_code` (and, on the re-exports,
//! `unused_imports`) allowance.
#![allow(dead_code)]

use std::io::Write;

pub mod attention;
pub mod cli;
pub mod data;
pub mod files;
pub mod gemm;
pub mod gpu;
pub mod qwen3vl;
pub mod serve;
pub mod wan_vae;

// The kernel tests' short names (`common::ctx()`); unused in other binaries.
#[allow(unused_imports)]
pub use data::{expect_err, rand};
#[allow(unused_imports)]
pub use gpu::ctx;

/// `CI`'s value when it is `true` or `1`.
fn ci() -> Option<String> {
    std::env::var("CI").ok().filter(|v| v == "true" || v == "1")
}

/// Skip the calling test for `reason`: one line on stderr naming the test,
/// or, under CI, a panic with the same line.
pub fn skip(reason: &str) {
    let line = format!("skipping {}: {reason}", test_name());
    if let Some(v) = ci() {
        panic!("CI={v}: {line}");
    }
    // Straight to the process's stderr, past libtest's capture (which holds
    // `eprintln!` output of passing tests back), so a plain `cargo test`
    // shows what was skipped.
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// Skip the calling test for want of an optional capability (cooperative
/// matrices, ...) that the system adapter need not have: one line on stderr,
/// also under CI, but a panic when `require` (e.g. `EWAM_REQUIRE_COOP`) is
/// `1` or `true`, for the CI step that runs on an adapter that has it.
pub fn skip_unless_required(require: &str, reason: &str) {
    let line = format!("skipping {}: {reason}", test_name());
    if let Ok(v) = std::env::var(require) {
        if v == "1" || v == "true" {
            panic!("{require}={v}: {line}");
        }
    }
    let _ = writeln!(std::io::stderr(), "{line}");
}

/// A command for `program` (the `ewam` binary, ...) that starts the way this
/// test binary did: through `tools/mesa-next-run` when it runs under it (the
/// runner exports `EWAM_RUNNER`; a child started with the system loader could
/// not load its lavapipe), else directly.
pub fn command(program: impl AsRef<std::ffi::OsStr>) -> std::process::Command {
    match std::env::var_os("EWAM_RUNNER").filter(|r| !r.is_empty()) {
        Some(runner) => {
            let mut c = std::process::Command::new(runner);
            c.arg(program);
            c
        }
        None => std::process::Command::new(program),
    }
}

/// The running test's name: libtest names each test's thread after it.
fn test_name() -> String {
    match std::thread::current().name() {
        Some(n) if n != "main" => n.to_string(),
        _ => "a test".to_string(),
    }
}
