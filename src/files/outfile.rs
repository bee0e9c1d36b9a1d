//! Output paths: what a writing command may replace, checked before it
//! computes anything.
//!
//! Every command that writes (`infer --out`, `init-weights --out`,
//! `init-inputs --out`, `probe --out DIR` and the files in it, `bench
//! --json`) calls [`check`] first. The writers themselves stay atomic (a
//! temporary `.<name>.partial-<pid>` in the same directory, renamed into
//! place, removed on every error path: `crate::files::stfile`), so what this module
//! decides is only *whether* the rename may happen:
//!
//! - a missing path in an existing directory: yes;
//! - an existing regular file: only with `--force`, and never when it is the
//!   same file (device and inode, so also through a hard link or a symbolic
//!   link) as one of the command's inputs;
//! - anything else at the path (a device node, FIFO, socket, directory, or a
//!   symbolic link, whatever it points to): never, `--force` or not; a
//!   rename would replace the node or the link itself. A link to a regular
//!   file is refused rather than followed: the message names its target, so
//!   the user can pass that path instead (docs/DECISIONS.md, "Output files");
//! - a path whose directory does not exist (or is not a directory): never.
//!
//! The check runs once, before the computation; a path that is replaced by
//! something else while the command computes is not checked again.

use std::os::unix::fs::{FileTypeExt, MetadataExt};
use std::path::Path;

use crate::{Error, Result};

/// What a command writes.
#[derive(Debug, Clone)]
pub enum Target<'a> {
    /// One file at this path.
    File(&'a Path),
    /// A directory (an existing one, or a missing one in an existing parent,
    /// created when the command writes) and the names of the files in it
    /// that the command writes or removes.
    Dir(&'a Path, &'a [String]),
}

/// One output of a command: the command and flag that name it in errors,
/// what it writes, whether `--force` was given, and the command's input
/// files (`(flag, path)`), which may never be overwritten.
#[derive(Debug, Clone)]
pub struct Output<'a> {
    pub command: &'a str,
    pub flag: &'a str,
    pub target: Target<'a>,
    pub force: bool,
    pub inputs: &'a [(&'a str, &'a Path)],
}

/// Check that `out` may be written: see the module documentation. Errors
/// name the command, the flag and the user's path; nothing is created.
pub fn check(out: &Output) -> Result<()> {
    match out.target {
        Target::File(path) => {
            parent_exists(out, path)?;
            check_file(out, path)
        }
        Target::Dir(dir, names) => {
            match std::fs::symlink_metadata(dir) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    return parent_exists(out, dir)
                }
                Err(source) => {
                    return Err(Error::Io {
                        path: dir.to_path_buf(),
                        source,
                    })
                }
                Ok(_) => {}
            }
            // A link to a directory is fine: the files go inside it.
            if !std::fs::metadata(dir).is_ok_and(|m| m.is_dir()) {
                return Err(refuse(out, dir, "exists and is not a directory"));
            }
            for name in names {
                check_file(out, &dir.join(name))?;
            }
            Ok(())
        }
    }
}

fn refuse(out: &Output, path: &Path, why: impl std::fmt::Display) -> Error {
    Error::arg(out.command, out.flag, format!("`{}` {why}", path.display()))
}

/// The directory `path` would be created in exists and is a directory.
fn parent_exists(out: &Output, path: &Path) -> Result<()> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    if path.file_name().is_none() {
        return Err(refuse(out, path, "does not name a file"));
    }
    match std::fs::metadata(parent) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(refuse(
            out,
            path,
            format_args!(
                "cannot be written: `{}` is not a directory",
                parent.display()
            ),
        )),
        Err(_) => Err(refuse(
            out,
            path,
            format_args!(
                "cannot be written: the directory `{}` does not exist",
                parent.display()
            ),
        )),
    }
}

/// What is at `path` when it is not a regular file, in words.
pub(crate) fn kind(path: &Path, t: std::fs::FileType) -> String {
    if t.is_symlink() {
        return match std::fs::read_link(path) {
            Ok(to) => format!("a symbolic link (to `{}`)", to.display()),
            Err(_) => "a symbolic link".into(),
        };
    }
    if t.is_dir() {
        "a directory".into()
    } else if t.is_fifo() {
        "a FIFO".into()
    } else if t.is_char_device() {
        "a character device".into()
    } else if t.is_block_device() {
        "a block device".into()
    } else if t.is_socket() {
        "a socket".into()
    } else {
        "not a regular file".into()
    }
}

/// One file: missing, or a regular file that is no input and `--force`.
fn check_file(out: &Output, path: &Path) -> Result<()> {
    let meta = match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(source) => {
            return Err(Error::Io {
                path: path.to_path_buf(),
                source,
            })
        }
        Ok(m) => m,
    };
    let t = meta.file_type();
    if !t.is_file() {
        return Err(refuse(
            out,
            path,
            format_args!(
                "is {}; refusing to replace it (only a regular file, with --force, or a new path can be written)",
                kind(path, t)
            ),
        ));
    }
    for (flag, input) in out.inputs {
        if let Ok(m) = std::fs::metadata(input) {
            if (m.dev(), m.ino()) == (meta.dev(), meta.ino()) {
                return Err(refuse(
                    out,
                    path,
                    format_args!(
                        "is the same file as {flag} `{}`; refusing to overwrite an input",
                        input.display()
                    ),
                ));
            }
        }
    }
    if !out.force {
        return Err(refuse(out, path, "exists; pass --force to replace it"));
    }
    Ok(())
}

/// The files a target writes, as absolute paths (the directory part
/// resolved where it exists) for comparing outputs with each other.
fn written_files(target: &Target<'_>) -> Vec<std::path::PathBuf> {
    let files: Vec<std::path::PathBuf> = match target {
        Target::File(p) => vec![p.to_path_buf()],
        Target::Dir(d, names) => names.iter().map(|n| d.join(n)).collect(),
    };
    files
        .into_iter()
        .map(|f| {
            let parent = f.parent().filter(|p| !p.as_os_str().is_empty());
            let dir = parent.unwrap_or(Path::new("."));
            let dir = std::fs::canonicalize(dir)
                .or_else(|_| std::path::absolute(dir))
                .unwrap_or_else(|_| dir.to_path_buf());
            match f.file_name() {
                Some(name) => dir.join(name),
                None => f,
            }
        })
        .collect()
}

/// Check that no two of one command's outputs (`(flag, target)`) write the
/// same file: one would silently replace the other.
pub fn check_apart(command: &str, outputs: &[(&str, Target<'_>)]) -> Result<()> {
    let files: Vec<(&str, Vec<std::path::PathBuf>)> = outputs
        .iter()
        .map(|(flag, t)| (*flag, written_files(t)))
        .collect();
    for (i, (flag, mine)) in files.iter().enumerate() {
        for (other, theirs) in &files[i + 1..] {
            if let Some(f) = mine.iter().find(|f| theirs.contains(f)) {
                return Err(Error::arg(
                    command,
                    *flag,
                    format!(
                        "`{}` is also written by {other}: one output would replace the other",
                        f.display()
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Check that a writing command may write the file `out` (given by `flag`)
/// before it computes anything: [`check`].
pub fn check_out_file(
    command: &str,
    flag: &str,
    out: &std::path::Path,
    force: bool,
    inputs: &[(&str, &std::path::Path)],
) -> Result<()> {
    check(&Output {
        command,
        flag,
        target: Target::File(out),
        force,
        inputs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two outputs of one command that name the same file (through other
    /// spellings of the directory too) are refused, naming both flags: once
    /// `infer --out d/frame_000.png --future-png d` replaced the outputs
    /// file with a PNG and exited 0.
    #[test]
    fn outputs_of_one_command_must_not_collide() {
        let dir = std::env::temp_dir().join(format!("ewam-apart-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        let names = vec!["frame_000.png".to_string(), "frame_001.png".to_string()];
        let out = dir.join("sub/../frame_001.png");
        let e = check_apart(
            "infer",
            &[
                ("--out", Target::File(&out)),
                ("--future-png", Target::Dir(&dir, &names)),
            ],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("--out") && e.contains("--future-png"), "{e}");
        assert!(e.contains("frame_001.png"), "{e}");
        let other = dir.join("outputs.safetensors");
        check_apart(
            "infer",
            &[
                ("--out", Target::File(&other)),
                ("--future-png", Target::Dir(&dir, &names)),
            ],
        )
        .unwrap();
        // A directory that does not exist yet.
        let fresh = dir.join("new");
        let inside = fresh.join("frame_000.png");
        let e = check_apart(
            "vae decode",
            &[
                ("--out", Target::Dir(&fresh, &names)),
                ("--arrays", Target::File(&inside)),
            ],
        );
        assert!(e.is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
