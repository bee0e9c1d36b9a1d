//! The house's rules (`tools/house.py`, docs/ARCHITECTURE.md "The house"):
//! they hold on this tree, and the checker finds each kind of breach in a
//! small tree built to break them.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Run the checker on `root`: (exit success, stdout).
fn house(root: &Path) -> (bool, String) {
    let out = Command::new("python3")
        .arg(repo().join("tools/house.py"))
        .arg("--root")
        .arg(root)
        .output()
        .expect("python3 runs tools/house.py");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    (out.status.success(), text)
}

fn write(root: &Path, rel: &str, text: &str) {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, text).unwrap();
}

#[test]
fn the_rules_hold_on_this_tree() {
    let (ok, text) = house(&repo());
    assert!(ok, "tools/house.py reports breaches:\n{text}");
    assert!(text.contains("every rule holds"), "{text}");
}

#[test]
fn the_checker_finds_every_kind_of_breach() {
    let dir = std::env::temp_dir().join(format!("ewam-house-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    write(
        &dir,
        "src/lib.rs",
        "pub mod a;\npub mod b;\npub mod c;\npub mod d;\npub mod commands;\npub mod fine;\n",
    );
    // a -> b -> c -> d -> a: a cycle through 4 files.
    write(&dir, "src/a.rs", "use crate::b::B;\npub struct A;\n");
    write(&dir, "src/b.rs", "use crate::c::C;\npub struct B;\n");
    write(&dir, "src/c.rs", "use crate::d::D;\npub struct C;\n");
    write(&dir, "src/d.rs", "use crate::a::A;\npub struct D;\n");
    // a library file importing the command folder
    write(&dir, "src/commands/mod.rs", "pub struct Cli;\n");
    let long_fn: String = (0..160)
        .map(|i| format!("    let _x{i} = {i};\n"))
        .collect();
    write(
        &dir,
        "src/fine.rs",
        &format!("use crate::commands::Cli;\npub fn long() {{\n{long_fn}}}\n"),
    );
    // a model named in the kernel crate's code (a comment is fine)
    write(
        &dir,
        "kernels/lib.rs",
        "// the ewam policy uses this\npub fn qwen_rope() {}\n",
    );
    let (ok, text) = house(&dir);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!ok, "the checker passed a broken tree:\n{text}");
    for want in [
        "a cycle through 4 files",
        "library file src/fine.rs imports src/commands/mod.rs",
        "kernel crate names a model: kernels/lib.rs:2 `qwen_rope`",
        "function long (src/fine.rs:2) is 162 lines",
    ] {
        assert!(text.contains(want), "missing `{want}` in:\n{text}");
    }
    assert!(
        !text.contains("kernels/lib.rs:1"),
        "a comment was flagged:\n{text}"
    );
}
