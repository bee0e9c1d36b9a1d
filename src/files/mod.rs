//! Files every model shares: named arrays files ([`arrays`]), streaming
//! safetensors reading and atomic writing ([`stfile`]), the strict schema
//! check ([`strict`]), the one strict, sharded checkpoint reader every
//! model loads through ([`checkpoint`]), how every input file is opened
//! (regular files only, [`input`]) and which output paths a writing command
//! may replace ([`outfile`]).

pub mod arrays;
pub mod checkpoint;
pub mod finite;
pub mod input;
pub mod outfile;
pub mod stfile;
pub mod strict;

pub use input::{read, read_to_string};
