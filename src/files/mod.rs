//! Files every model shares: named arrays files ([`arrays`]), streaming
//! safetensors reading and atomic writing ([`stfile`]), the strict schema
//! check of every checkpoint loader ([`strict`]) and which output paths a
//! writing command may replace ([`outfile`]).

pub mod arrays;
pub mod outfile;
pub mod stfile;
pub mod strict;
