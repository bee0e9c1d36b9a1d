//! The WGSL sources, one kernel file per family under `shaders/`, each
//! compiled after the prelude files it declares from `shaders/common/`.
//!
//! WGSL has no includes, so the helpers several kernels share (packed weight
//! decoding, row maps, grid indices, the GEMM and attention contracts) live
//! once under `shaders/common/`, and each [`Shader`] is the concatenation of
//! its prelude files and its kernel file, in that order, built at compile
//! time. Kernels are specialised with `override` constants, never by text
//! substitution, so the concatenated text is what naga validates
//! (`tests/shaders.rs`) and what the pipeline cache compiles.

/// A shader compiled into the engine.
#[derive(Debug)]
pub struct Shader {
    /// File stem of the kernel, also the pipeline label prefix: `gemm` for
    /// `shaders/gemm.wgsl`.
    pub name: &'static str,
    /// Stems of the `shaders/common/` files prepended to the kernel file, in
    /// order: `decode` for `shaders/common/decode.wgsl`.
    pub prelude: &'static [&'static str],
    /// The full text compiled: the prelude files, then the kernel file.
    pub source: &'static str,
}

/// `shader!(IDENT, "stem", ["prelude", ...])`: a [`Shader`] whose source is
/// `shaders/common/<prelude>.wgsl ...` followed by `shaders/<stem>.wgsl`.
macro_rules! shader {
    ($ident:ident, $name:literal, [$($prelude:literal),* $(,)?]) => {
        #[doc = concat!("`shaders/", $name, ".wgsl` after its prelude.")]
        pub static $ident: Shader = Shader {
            name: $name,
            prelude: &[$($prelude),*],
            source: concat!(
                $(include_str!(concat!("../shaders/common/", $prelude, ".wgsl")),)*
                include_str!(concat!("../shaders/", $name, ".wgsl")),
            ),
        };
    };
}

shader!(GEMM, "gemm", ["decode", "rows", "gemm_io"]);
shader!(
    GEMM_SUBGROUP,
    "gemm_subgroup",
    ["decode", "rows", "gemm_io"]
);
shader!(
    GEMM_COOP8,
    "gemm_coop8",
    ["coop_enable", "decode", "rows", "gemm_io", "gemm_coop"]
);
shader!(
    GEMM_COOP16,
    "gemm_coop16",
    ["coop_enable", "decode", "rows", "gemm_io", "gemm_coop"]
);
shader!(ATTENTION, "attention", ["attention_io"]);
shader!(ATTENTION_NAIVE, "attention_naive", []);
shader!(ATTENTION_SUBGROUP, "attention_subgroup", ["attention_io"]);
shader!(
    ATTENTION_COOP8,
    "attention_coop8",
    ["coop_enable", "attention_io", "attention_coop"]
);
shader!(
    ATTENTION_COOP16,
    "attention_coop16",
    ["coop_enable", "attention_io", "attention_coop"]
);
shader!(NORM, "norm", ["decode", "rows", "grid"]);
shader!(ROPE, "rope", ["decode", "rows", "grid"]);
shader!(HEAD_ROPE, "head_rope", ["decode", "rows", "grid"]);
shader!(ATTENTION_GQA, "attention_gqa", ["rows"]);
shader!(EMBED, "embed", ["grid"]);
shader!(ELEMENTWISE, "elementwise", ["decode", "rows", "grid"]);
shader!(PATCH, "patch", ["rows", "grid"]);
shader!(FLOW, "flow", ["grid"]);
shader!(REDUCE, "reduce", ["rows"]);
shader!(ARGMAX, "argmax", []);
shader!(GREEDY, "greedy", []);
shader!(CHECK, "check", []);
shader!(GATHER, "gather", ["decode", "rows", "grid"]);
shader!(CONV2D, "conv2d", ["decode", "conv_io"]);
shader!(CONV2D_SUBGROUP, "conv2d_subgroup", ["decode", "conv_io"]);
shader!(CHANNEL_NORM, "channel_norm", ["decode", "grid"]);
shader!(SHUFFLE, "shuffle", ["grid"]);
shader!(ATTENTION_WIDE, "attention_wide", ["grid"]);

/// Every shader the engine compiles; the validation test checks this list
/// against the kernel files on disk and every prelude file against the
/// lists' use of it.
pub static ALL: &[&Shader] = &[
    &GEMM,
    &GEMM_SUBGROUP,
    &GEMM_COOP8,
    &GEMM_COOP16,
    &ATTENTION,
    &ATTENTION_NAIVE,
    &ATTENTION_SUBGROUP,
    &ATTENTION_COOP8,
    &ATTENTION_COOP16,
    &NORM,
    &ROPE,
    &HEAD_ROPE,
    &ATTENTION_GQA,
    &EMBED,
    &ELEMENTWISE,
    &PATCH,
    &FLOW,
    &REDUCE,
    &ARGMAX,
    &GREEDY,
    &CHECK,
    &GATHER,
    &CONV2D,
    &CONV2D_SUBGROUP,
    &CHANNEL_NORM,
    &SHUFFLE,
    &ATTENTION_WIDE,
];
