//! The WGSL sources, one file per kernel family under `shaders/`.
//!
//! Each is plain WGSL (specialised with `override` constants, never by text
//! substitution), so naga can validate the files as they are on disk.

/// A shader file compiled into the engine.
#[derive(Debug)]
pub struct Shader {
    /// File stem, also the pipeline label prefix: `gemm` for `shaders/gemm.wgsl`.
    pub name: &'static str,
    pub source: &'static str,
}

macro_rules! shader {
    ($ident:ident, $name:literal) => {
        pub static $ident: Shader = Shader {
            name: $name,
            source: include_str!(concat!("../shaders/", $name, ".wgsl")),
        };
    };
}

shader!(GEMM, "gemm");
shader!(GEMM_SUBGROUP, "gemm_subgroup");
shader!(ATTENTION, "attention");
shader!(ATTENTION_NAIVE, "attention_naive");
shader!(ATTENTION_SUBGROUP, "attention_subgroup");
shader!(NORM, "norm");
shader!(ROPE, "rope");
shader!(EMBED, "embed");
shader!(ELEMENTWISE, "elementwise");
shader!(PATCH, "patch");
shader!(FLOW, "flow");
shader!(REDUCE, "reduce");

/// Every shader the engine compiles; the validation test checks this list
/// against the files on disk.
pub static ALL: &[&Shader] = &[
    &GEMM,
    &GEMM_SUBGROUP,
    &ATTENTION,
    &ATTENTION_NAIVE,
    &ATTENTION_SUBGROUP,
    &NORM,
    &ROPE,
    &EMBED,
    &ELEMENTWISE,
    &PATCH,
    &FLOW,
    &REDUCE,
];
