//! The command-line tests' side of the `ewam` binary: run it with stdout and
//! stderr as one text, and expect it to succeed or to fail with a message.

use std::path::Path;
use std::process::{Command, Output};

/// Run `ewam ARGS` (through [`super::command`]): whether it succeeded, and
/// its stdout followed by its stderr.
pub fn ewam(args: &[&str]) -> (bool, String) {
    let out = super::command(env!("CARGO_BIN_EXE_ewam"))
        .args(args)
        .output()
        .expect("run ewam");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

/// `ewam ARGS` must succeed; its text.
pub fn ok(args: &[&str]) -> String {
    let (success, text) = ewam(args);
    assert!(success, "ewam {args:?} failed:\n{text}");
    text
}

/// `ewam ARGS` must fail with every one of `needles` in its message.
pub fn fails(args: &[&str], needles: &[&str]) {
    let (success, text) = ewam(args);
    assert!(!success, "ewam {args:?} succeeded:\n{text}");
    for n in needles {
        assert!(text.contains(n), "ewam {args:?}: no `{n}` in:\n{text}");
    }
}

/// A path as a command-line argument.
pub fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Run `cmd`, which must succeed (its stderr the failure's message); its
/// output.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}
