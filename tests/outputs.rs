//! Output paths (issue 12, "Why" 1, 2 and 7): the real `ewam` binary
//! refuses, before it computes anything, to write over a FIFO, a device
//! node, a symbolic link, a directory, an input file (also through a hard
//! link) or an existing file without `--force`, and names a missing output
//! directory and a reversed `--intervene` range with the user's words. Each
//! refusal leaves what is at the path as it was (type, inode, bytes or link
//! target) and no temporary file behind.

mod common;

use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::process::Output;

use common::files::{fixture, scratch};

fn ewam(args: &[&str]) -> Output {
    common::command(env!("CARGO_BIN_EXE_ewam"))
        .args(args)
        .output()
        .unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// What is at a path: file type, device and inode, and its bytes (regular
/// file) or link target (symbolic link).
#[derive(Debug, PartialEq)]
struct Snapshot {
    kind: String,
    dev_ino: (u64, u64),
    content: Vec<u8>,
}

fn snapshot(p: &Path) -> Snapshot {
    let m = std::fs::symlink_metadata(p).unwrap();
    let t = m.file_type();
    let content = if t.is_symlink() {
        std::fs::read_link(p)
            .unwrap()
            .into_os_string()
            .into_encoded_bytes()
    } else if t.is_file() {
        std::fs::read(p).unwrap()
    } else {
        Vec::new()
    };
    Snapshot {
        kind: format!("{t:?}"),
        dev_ino: (m.dev(), m.ino()),
        content,
    }
}

/// No `.NAME.partial-PID` temporary file anywhere under `dir`.
fn assert_no_temp(dir: &Path) {
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        assert!(!name.contains(".partial-"), "temporary file {name} left");
        if e.file_type().unwrap().is_dir() {
            assert_no_temp(&e.path());
        }
    }
}

/// `args` fail with exit code 1 and a message holding every needle, and
/// leave `path` exactly as it was and no temporary file in `dir`.
fn refused(args: &[&str], path: &Path, dir: &Path, needles: &[&str]) {
    let before = snapshot(path);
    let o = ewam(args);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: stderr {err:?} lacks {n:?}");
    }
    assert!(!err.contains(".partial-"), "{args:?}: {err}");
    assert_eq!(
        snapshot(path),
        before,
        "{args:?} changed {}",
        path.display()
    );
    assert_no_temp(dir);
}

/// `infer --cpu` of the tiny fixture into `out` (plus `extra`).
fn infer_args<'a>(w: &'a Path, i: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "infer",
        "--cpu",
        "--steps",
        "2",
        "--weights",
        s(w),
        "--inputs",
        s(i),
        "--out",
        s(out),
    ];
    v.extend_from_slice(extra);
    v
}

/// Copies of the tiny fixture's weights and inputs in `dir`.
fn copies(dir: &Path) -> (PathBuf, PathBuf) {
    let (w, i) = (
        dir.join("model.safetensors"),
        dir.join("inputs.safetensors"),
    );
    std::fs::copy(fixture("tiny-isolated", "model"), &w).unwrap();
    std::fs::copy(fixture("tiny-isolated", "inputs"), &i).unwrap();
    (w, i)
}

fn as_str(v: &[String]) -> Vec<&str> {
    v.iter().map(|x| x.as_str()).collect()
}

fn run_ok(cmd: &str, args: &[&str]) {
    let st = std::process::Command::new(cmd).args(args).status().unwrap();
    assert!(st.success(), "{cmd} {args:?}");
}

/// A FIFO at `--out` of every writing command is refused, with or without
/// --force (before: `infer` renamed a regular file over it, rc 0).
#[test]
fn fifo_is_never_replaced() {
    let dir = scratch("out_fifo");
    let (w, i) = copies(&dir);
    let f = dir.join("fifo");
    run_ok("mkfifo", &[s(&f)]);
    let needles = ["--out", s(&f), "is a FIFO"];
    for force in [&[][..], &["--force"]] {
        refused(&infer_args(&w, &i, &f, force), &f, &dir, &needles);
        let mut a = vec!["init-weights", "--preset", "tiny", "--seed", "1"];
        a.extend(["--out", s(&f)]);
        a.extend_from_slice(force);
        refused(&a, &f, &dir, &needles);
        let mut a = vec!["init-inputs", "--weights", s(&w), "--out", s(&f)];
        a.extend_from_slice(force);
        refused(&a, &f, &dir, &needles);
        let mut a = vec!["bench", "--weights", s(&w), "--json", s(&f)];
        a.extend_from_slice(force);
        refused(&a, &f, &dir, &["--json", s(&f), "is a FIFO"]);
    }
}

/// A symbolic link at `--out` is refused even with --force: the link stays,
/// its target's bytes stay (before: the link was replaced by a regular
/// file, rc 0).
#[test]
fn symlink_is_never_replaced_nor_followed() {
    let dir = scratch("out_symlink");
    let (w, i) = copies(&dir);
    let target = dir.join("target.txt");
    std::fs::write(&target, b"keep me").unwrap();
    let link = dir.join("link.safetensors");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let dangling = dir.join("dangling.safetensors");
    std::os::unix::fs::symlink(dir.join("nowhere"), &dangling).unwrap();
    for force in [&[][..], &["--force"]] {
        for l in [&link, &dangling] {
            refused(
                &infer_args(&w, &i, l, force),
                l,
                &dir,
                &["--out", s(l), "is a symbolic link"],
            );
        }
    }
    assert_eq!(std::fs::read(&target).unwrap(), b"keep me");
    assert!(!dir.join("nowhere").exists());
}

/// A character device like /dev/null at `--out` (before: `ewam infer` run
/// as root replaced the node with a 3848-byte regular file). Needs root to
/// create the node; skipped with the reason otherwise.
#[test]
fn char_device_is_never_replaced() {
    let dir = scratch("out_chardev");
    let (w, i) = copies(&dir);
    let dev = dir.join("null");
    let made = std::process::Command::new("mknod")
        .args(["-m", "666", s(&dev), "c", "1", "3"])
        .output();
    match made {
        Ok(o) if o.status.success() => {}
        other => {
            eprintln!(
                "skipping char_device_is_never_replaced: mknod needs root (CAP_MKNOD): {other:?}"
            );
            return;
        }
    }
    for force in [&[][..], &["--force"]] {
        refused(
            &infer_args(&w, &i, &dev, force),
            &dev,
            &dir,
            &["--out", s(&dev), "is a character device"],
        );
    }
}

/// `--out` naming an input (the same path spelled otherwise, a hard link, a
/// symbolic link to it given as the input) is refused even with --force
/// (before: rc 0 and the weights file overwritten by the outputs).
#[test]
fn an_input_is_never_overwritten() {
    let dir = scratch("out_input");
    let (w, i) = copies(&dir);
    let other_spelling = dir.join(".").join("model.safetensors");
    let hard = dir.join("hard-link.safetensors");
    std::fs::hard_link(&i, &hard).unwrap();
    let via_link = dir.join("inputs-link.safetensors");
    std::os::unix::fs::symlink(&i, &via_link).unwrap();
    for force in [&[][..], &["--force"]] {
        refused(
            &infer_args(&w, &i, &w, force),
            &w,
            &dir,
            &["--out", "is the same file as --weights", s(&w)],
        );
        refused(
            &infer_args(&w, &i, &other_spelling, force),
            &w,
            &dir,
            &["is the same file as --weights"],
        );
        refused(
            &infer_args(&w, &i, &hard, force),
            &i,
            &dir,
            &["--out", s(&hard), "is the same file as --inputs", s(&i)],
        );
        refused(
            &infer_args(&w, &via_link, &i, force),
            &i,
            &dir,
            &["is the same file as --inputs"],
        );
        let mut a = vec!["init-inputs", "--weights", s(&w), "--out", s(&w)];
        a.extend_from_slice(force);
        refused(&a, &w, &dir, &["is the same file as --weights"]);
        let mut a = vec!["bench", "--weights", s(&w), "--json", s(&w)];
        a.extend_from_slice(force);
        refused(&a, &w, &dir, &["--json", "is the same file as --weights"]);
    }
    // The weights still load: a call into a fresh path succeeds.
    let out = dir.join("out.safetensors");
    let o = ewam(&infer_args(&w, &i, &out, &[]));
    assert!(o.status.success(), "{}", stderr(&o));
}

/// A missing output directory is named with the user's path before any
/// work (before: reported with the temporary file's name, after the whole
/// computation); the check precedes even reading the inputs.
#[test]
fn missing_directory_is_named_first() {
    let dir = scratch("out_nodir");
    let (w, i) = copies(&dir);
    let out = dir.join("no-such-dir").join("out.safetensors");
    let needles = ["--out", s(&out), "does not exist", "no-such-dir"];
    let o = ewam(&infer_args(&w, &i, &out, &[]));
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for n in needles {
        assert!(err.contains(n), "stderr {err:?} lacks {n:?}");
    }
    assert!(!err.contains(".partial-"), "{err}");
    // Before the inputs are read: a missing inputs file is not what fails.
    let o = ewam(&infer_args(&w, &dir.join("absent.safetensors"), &out, &[]));
    let err = stderr(&o);
    assert!(err.contains(s(&out)) && !err.contains("absent"), "{err}");
    for args in [
        vec![
            "init-weights",
            "--preset",
            "tiny",
            "--seed",
            "1",
            "--out",
            s(&out),
        ],
        vec!["init-inputs", "--weights", s(&w), "--out", s(&out)],
    ] {
        let o = ewam(&args);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(s(&out)) && err.contains("does not exist"),
            "{err}"
        );
    }
    // probe --out DIR: a missing DIR is fine, a missing parent is not.
    let deep = dir.join("no-such-dir").join("probe");
    let o = ewam(&[
        "probe",
        "--weights",
        s(&w),
        "--inputs",
        s(&i),
        "--out",
        s(&deep),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains(s(&deep)) && err.contains("does not exist"),
        "{err}"
    );
    assert!(!dir.join("no-such-dir").exists());
    assert_no_temp(&dir);
}

/// An existing regular file is replaced only with --force, atomically
/// (before: replaced without asking).
#[test]
fn existing_file_needs_force() {
    let dir = scratch("out_force");
    let (w, i) = copies(&dir);
    let out = dir.join("out.safetensors");
    std::fs::write(&out, b"an earlier result").unwrap();
    refused(
        &infer_args(&w, &i, &out, &[]),
        &out,
        &dir,
        &["--out", s(&out), "exists", "--force"],
    );
    let a = ["init-inputs", "--weights", s(&w), "--out", s(&out)];
    refused(&a, &out, &dir, &["--out", s(&out), "--force"]);
    let o = ewam(&infer_args(&w, &i, &out, &["--force"]));
    assert!(o.status.success(), "{}", stderr(&o));
    let arrays = ewam::files::arrays::read_arrays(&out).unwrap();
    assert!(arrays.contains_key("action"), "{:?}", arrays.keys());
    assert_no_temp(&dir);
    // A directory where a file is expected is never replaced.
    let sub = dir.join("sub");
    std::fs::create_dir(&sub).unwrap();
    refused(
        &infer_args(&w, &i, &sub, &["--force"]),
        &sub,
        &dir,
        &["is a directory"],
    );
}

/// `probe --out DIR`: DIR must be a directory; files of an earlier probe in
/// it are replaced (or removed when stale) only with --force.
#[test]
fn probe_folder_follows_the_same_rules() {
    let dir = scratch("out_probe");
    let (w, i) = copies(&dir);
    let probe = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "probe",
            "--steps",
            "2",
            "--weights",
            s(&w),
            "--inputs",
            s(&i),
            "--out",
            s(out),
        ];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    // DIR is a regular file.
    let file = dir.join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let a = probe(&file, &["--force"]);
    refused(
        &as_str(&a),
        &file,
        &dir,
        &["--out", s(&file), "not a directory"],
    );
    // A FIFO where a probe file goes.
    let out = dir.join("probe");
    std::fs::create_dir(&out).unwrap();
    let f = out.join("handoff.png");
    run_ok("mkfifo", &[s(&f)]);
    let a = probe(&out, &["--force"]);
    refused(&as_str(&a), &f, &dir, &[s(&f), "is a FIFO"]);
    std::fs::remove_file(&f).unwrap();
    // An earlier result (a stale intervened file too) needs --force.
    let old = out.join("allocation-intervened.csv");
    std::fs::write(&old, b"earlier").unwrap();
    let a = probe(&out, &[]);
    refused(&as_str(&a), &old, &dir, &[s(&old), "exists", "--force"]);
    if common::ctx().is_none() {
        return;
    }
    let a = probe(&out, &["--force"]);
    let o = ewam(&as_str(&a));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!old.exists(), "stale intervened file kept");
    assert!(out.join("allocation.csv").is_file());
    assert_no_temp(&dir);
}

/// A reversed block range says so (before: "outside the model's blocks"),
/// in `infer` and `probe`, and writes nothing.
#[test]
fn reversed_intervene_range_says_reversed() {
    let dir = scratch("out_reversed");
    let (w, i) = copies(&dir);
    let out = dir.join("out.safetensors");
    let o = ewam(&infer_args(&w, &i, &out, &["--intervene", "future@2-1"]));
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for n in ["--intervene", "future@2-1", "reversed", "1-2"] {
        assert!(err.contains(n), "stderr {err:?} lacks {n:?}");
    }
    assert!(!err.contains("outside"), "{err}");
    let p = dir.join("p");
    for flag in ["--intervene", "--capture"] {
        let o = ewam(&[
            "probe",
            "--weights",
            s(&w),
            "--inputs",
            s(&i),
            "--out",
            s(&p),
            flag,
            "future@2-1",
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(flag) && err.contains("reversed"), "{err}");
    }
    assert!(!out.exists() && !p.exists());
    assert_no_temp(&dir);
}

/// The preset weights cache (`demo`, `bench`, `tune`): a file that does not
/// load is rewritten, a FIFO in its place is refused by name (before: the
/// open blocked on the FIFO forever).
#[test]
fn weights_cache_rewrites_a_bad_file_but_never_a_fifo() {
    let dir = scratch("out_cache");
    let cached = dir.join("tiny-seed0-f32.safetensors");
    run_ok("mkfifo", &[s(&cached)]);
    let bench = [
        "bench",
        "--preset",
        "tiny",
        "--steps",
        "1",
        "--batch",
        "1",
        "--reps",
        "1",
        "--vl-tokens",
        "4",
        "--cache",
        s(&dir),
    ];
    refused(&bench, &cached, &dir, &["--cache", s(&cached), "is a FIFO"]);
    std::fs::remove_file(&cached).unwrap();
    std::fs::write(&cached, b"not a weights file").unwrap();
    if common::ctx().is_none() {
        return;
    }
    let o = ewam(&bench);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(ewam::models::ewam::WeightFile::open(&cached).is_ok());
    assert_no_temp(&dir);
}
