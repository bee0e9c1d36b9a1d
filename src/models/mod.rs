//! The models the engine runs on the graph layer, one module each.

pub mod ewam;
pub mod qwen3vl;
pub mod wan_vae;
