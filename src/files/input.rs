//! How every input file is opened: a regular file only. A FIFO, a device
//! (`/dev/zero`), a socket or a directory given where a file is read is an
//! error naming the path and what is there, before anything blocks or
//! reads without end; the check is made on the path (following symbolic
//! links, which may point at a regular file) and again on the opened handle.
//! Whole-file reads are capped ([`read_capped`]).

use std::fs::File;
use std::io::Read;
use std::path::Path;

use super::outfile::kind;
use super::stfile::io_err;
use crate::{Error, Result};

/// The largest file [`read`] and [`read_to_string`] take (1 GiB): images,
/// configs, tokenizers, the tuner's cache (checkpoints are read by range).
pub const MAX_READ_BYTES: u64 = 1 << 30;

fn not_regular(path: &Path, t: std::fs::FileType) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: format!("is {}, not a regular file", kind(path, t)),
    }
}

/// Open `path` for reading if it is a regular file (see the module docs).
pub fn open(path: &Path) -> Result<File> {
    let meta = std::fs::metadata(path).map_err(io_err(path))?;
    if !meta.is_file() {
        return Err(not_regular(path, meta.file_type()));
    }
    let file = File::open(path).map_err(io_err(path))?;
    let meta = file.metadata().map_err(io_err(path))?;
    if !meta.is_file() {
        return Err(not_regular(path, meta.file_type()));
    }
    Ok(file)
}

/// The bytes of the regular file at `path`, at most `max` of them (a larger
/// file is an error naming its size and the bound).
pub fn read_capped(path: &Path, max: u64) -> Result<Vec<u8>> {
    let file = open(path)?;
    let len = file.metadata().map_err(io_err(path))?.len();
    if len > max {
        return Err(Error::File {
            path: path.to_path_buf(),
            message: format!("{len} bytes, over the limit of {max} bytes for this file"),
        });
    }
    let mut out = Vec::with_capacity(len as usize);
    // `take`: a file that grows while it is read still stops at the bound.
    file.take(max + 1)
        .read_to_end(&mut out)
        .map_err(io_err(path))?;
    if out.len() as u64 > max {
        return Err(Error::File {
            path: path.to_path_buf(),
            message: format!("grew past the limit of {max} bytes while being read"),
        });
    }
    Ok(out)
}

/// The bytes of the regular file at `path` (at most [`MAX_READ_BYTES`]).
pub fn read(path: &Path) -> Result<Vec<u8>> {
    read_capped(path, MAX_READ_BYTES)
}

/// The UTF-8 text of the regular file at `path` (at most
/// [`MAX_READ_BYTES`]); text that is not UTF-8 is an error naming the file.
pub fn read_to_string(path: &Path) -> Result<String> {
    String::from_utf8(read(path)?).map_err(|e| Error::File {
        path: path.to_path_buf(),
        message: format!("not UTF-8 text ({e})"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_are_read() {
        let dir = std::env::temp_dir().join(format!("ewam-input-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("a.txt");
        std::fs::write(&file, "hello").unwrap();
        assert_eq!(read_to_string(&file).unwrap(), "hello");
        let e = read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("a directory") && e.contains("not a regular file"),
            "{e}"
        );
        let e = read(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
        let e = read_capped(&file, 3).unwrap_err().to_string();
        assert!(e.contains("5 bytes") && e.contains("limit of 3"), "{e}");
        std::fs::write(&file, [0xff, 0xfe]).unwrap();
        let e = read_to_string(&file).unwrap_err().to_string();
        assert!(e.contains("not UTF-8"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
