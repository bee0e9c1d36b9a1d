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
fn kind(path: &Path, t: std::fs::FileType) -> String {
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
