//! Files every model shares: named arrays files ([`arrays`]), streaming
//! safetensors reading and atomic writing ([`stfile`]), the strict schema
//! check ([`strict`]), the one strict, sharded checkpoint reader every
//! model loads through ([`checkpoint`]) and which output paths a writing
//! command may replace ([`outfile`]).

pub mod arrays;
pub mod checkpoint;
pub mod outfile;
pub mod stfile;
pub mod strict;

use std::path::Path;

/// The bytes of the file at `path` (an error naming it).
pub fn read(path: &Path) -> crate::Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| crate::Error::Io {
        path: path.to_path_buf(),
        source,
    })
}
