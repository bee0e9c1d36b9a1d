//! `ewam demo`, the README's first command, end to end (one flow step to
//! keep it short): it prints the action chunk, every part of the latency
//! split and the attention table, and writes the camera image and the
//! predicted future frames as PNGs it names, which open as pictures of the
//! canvas. A second run reuses the cached bundle and replaces its own
//! pictures; an explicit `--out` holding them is refused without `--force`.

mod common;

use std::path::PathBuf;

/// `ewam demo ARGS`: whether it succeeded, and its stdout and stderr.
fn demo(args: &[&str]) -> (bool, String) {
    common::cli::ewam(&[&["demo"][..], args].concat())
}

/// The PNG paths the demo printed (lines ending in `.png`).
fn named_pngs(text: &str) -> Vec<PathBuf> {
    text.lines()
        .filter_map(|l| l.split_whitespace().last())
        .filter(|w| w.ends_with(".png"))
        .map(PathBuf::from)
        .collect()
}

#[test]
fn demo_prints_the_split_and_writes_pictures() {
    if common::ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("demo_cli");
    let cache = dir.join("cache");
    let c = cache.to_str().unwrap();
    let (ok, text) = demo(&["--steps", "1", "--cache", c]);
    assert!(ok, "ewam demo failed:\n{text}");
    for needle in [
        "action chunk [16, 16]",
        "VAE encode",
        "Qwen3-VL",
        "policy, once per call",
        "policy, per flow step",
        "end to end, one submission",
        "predicted future: 2 latent frames -> 5 frames",
        "attention allocation",
    ] {
        assert!(text.contains(needle), "no `{needle}` in:\n{text}");
    }
    let pngs = named_pngs(&text);
    assert_eq!(pngs.len(), 6, "camera + 5 frames named in:\n{text}");
    assert!(pngs[0].ends_with("camera.png"), "{pngs:?}");
    for p in &pngs {
        let img = image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        // the small preset's canvas: 16 x (20, 24)
        assert_eq!((img.width(), img.height()), (384, 320), "{}", p.display());
        let rgb = img.to_rgb8();
        let first = rgb.get_pixel(0, 0);
        assert!(
            rgb.pixels().any(|px| px != first),
            "{}: a flat picture",
            p.display()
        );
    }

    assert!(cache
        .join("demo")
        .join(ewam::commands::demo::MARKER)
        .is_file());

    // Again: the cached bundle is reused and the demo's own pictures replaced.
    let (ok, text) = demo(&["--steps", "1", "--cache", c]);
    assert!(ok, "second ewam demo failed:\n{text}");
    assert!(
        !text.contains("writing a random"),
        "bundle rewritten:\n{text}"
    );

    // An explicit --out with those files: refused without --force.
    let out = dir.join("pictures");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("camera.png"), b"mine").unwrap();
    let o = out.to_str().unwrap();
    let (ok, text) = demo(&["--steps", "1", "--cache", c, "--out", o]);
    assert!(!ok && text.contains("--force"), "{text}");
    assert_eq!(std::fs::read(out.join("camera.png")).unwrap(), b"mine");
}
