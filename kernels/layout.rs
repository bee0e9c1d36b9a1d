//! The sizes of the kernels' Rust parameter blocks, in one place, so that a
//! test (`tests/params_layout.rs`) can check each against the WGSL struct it
//! is uploaded as (the uniform at `@group(0) @binding(0)` of its shader,
//! reflected with naga): a field added on one side only changes one size.

use crate::shaders::{self, Shader};
use crate::{
    argmax, attention, attention_gqa, attention_naive, attention_wide, channel_norm, check, conv2d,
    elementwise, embed, flow, gather, gemm, greedy, head_rope, norm, patch, reduce, rope, shuffle,
};

/// One Rust parameter block and the WGSL struct it is bound as.
#[derive(Debug, Clone, Copy)]
pub struct ParamsLayout {
    /// The shader whose `@group(0) @binding(0)` uniform is the block.
    pub shader: &'static Shader,
    /// Name of the WGSL struct of that uniform.
    pub struct_name: &'static str,
    /// `std::mem::size_of` of the Rust struct the launcher uploads.
    pub rust_size: usize,
}

/// Every (shader, parameter block) pair the launchers bind: each shader of
/// [`shaders::ALL`] once.
pub fn params_layouts() -> Vec<ParamsLayout> {
    let entry = |shader: &'static Shader, rust_size: usize| ParamsLayout {
        shader,
        struct_name: "Params",
        rust_size,
    };
    vec![
        entry(&shaders::GEMM, gemm::PARAMS_SIZE),
        entry(&shaders::GEMM_SUBGROUP, gemm::PARAMS_SIZE),
        entry(&shaders::GEMM_COOP8, gemm::PARAMS_SIZE),
        entry(&shaders::GEMM_COOP16, gemm::PARAMS_SIZE),
        entry(&shaders::ATTENTION, attention::PARAMS_SIZE),
        entry(&shaders::ATTENTION_SUBGROUP, attention::PARAMS_SIZE),
        entry(&shaders::ATTENTION_COOP8, attention::PARAMS_SIZE),
        entry(&shaders::ATTENTION_COOP16, attention::PARAMS_SIZE),
        entry(&shaders::ATTENTION_NAIVE, attention_naive::PARAMS_SIZE),
        entry(&shaders::NORM, norm::PARAMS_SIZE),
        entry(&shaders::ROPE, rope::PARAMS_SIZE),
        entry(&shaders::HEAD_ROPE, head_rope::PARAMS_SIZE),
        entry(&shaders::ATTENTION_GQA, attention_gqa::PARAMS_SIZE),
        entry(&shaders::EMBED, embed::PARAMS_SIZE),
        entry(&shaders::ELEMENTWISE, elementwise::PARAMS_SIZE),
        entry(&shaders::PATCH, patch::PARAMS_SIZE),
        entry(&shaders::FLOW, flow::PARAMS_SIZE),
        entry(&shaders::REDUCE, reduce::PARAMS_SIZE),
        entry(&shaders::ARGMAX, argmax::PARAMS_SIZE),
        entry(&shaders::GREEDY, greedy::PARAMS_SIZE),
        entry(&shaders::CHECK, check::PARAMS_SIZE),
        entry(&shaders::GATHER, gather::PARAMS_SIZE),
        entry(&shaders::CONV2D, conv2d::PARAMS_SIZE),
        entry(&shaders::CONV2D_SUBGROUP, conv2d::PARAMS_SIZE),
        entry(&shaders::CHANNEL_NORM, channel_norm::PARAMS_SIZE),
        entry(&shaders::SHUFFLE, shuffle::PARAMS_SIZE),
        entry(&shaders::ATTENTION_WIDE, attention_wide::PARAMS_SIZE),
    ]
}
