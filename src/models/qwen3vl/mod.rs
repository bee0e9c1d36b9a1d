//! Qwen3-VL (SPEC section 11): image(s) and an instruction in, the VL
//! stream's hidden states out.

pub mod config;
pub mod dir;
pub mod engine;
pub mod forward;
pub mod image;
pub mod init;
pub mod positions;
pub mod prompt;
pub mod reference;
pub mod weights;
