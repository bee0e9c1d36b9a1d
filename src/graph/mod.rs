//! The model-agnostic graph layer: a model's forward records kernel launches
//! against symbolic buffers ([`Graph`], [`ops`]); [`resolve`] lays the
//! recording out into dispatch lists, computes liveness from it, places
//! temporaries by liveness ([`arena`]) and builds every launch once; a
//! model's engine keeps its resolved plans in a [`PlanCache`] ([`cache`]).
//!
//! ```text
//! forward ──records──> Graph { buffers (id, shape, dtype, class), ops (typed launches), marks }
//!                        │ resolve(layout: sections -> lists)
//!                        v
//!                      Resolved { Env (id -> Tensor), dispatch lists, marks -> positions, memory }
//! ```

pub mod arena;
pub mod cache;
pub mod kernel;
pub mod ops;
pub mod ops_conv;
pub mod ops_decode;
pub mod ops_rows;
pub mod ops_vae;
pub mod ops_vl;
pub mod recorder;
pub mod resolve;

pub use cache::PlanCache;
pub use kernel::Kernel;
pub use ops::{
    linear, Attention, AttentionTensors, Axpby, CheckFinite, CheckSlot, CopyRows, Gate, Gemm,
    MeanRows, Modulation, Norm, Patch, Projection, QkNorm, RopeTable, Silu, Telemetry, Tiles,
    TimeEmbed,
};
pub use ops_conv::{ChannelNorm, Conv2d, Resample};
pub use ops_decode::{Argmax, GreedyStep};
pub use ops_rows::{Gather, Scatter, Swiglu};
pub use ops_vae::WideAttention;
pub use recorder::{BufId, Class, Graph, OpId, ScopeName, Val, HERE};
pub use resolve::{resolve, Env, Layout, Memory, Placed, Resolved};

/// A kernel's adapter-limit error ([`crate::Error::Limit`]) from building
/// the plan of an input of `size` (the image, latent or prompt in the user's
/// terms), said in those terms, with `advice` on what to do; other errors
/// pass unchanged.
pub fn limit_in_user_terms(
    e: crate::Error,
    (what, argument): (&str, &str),
    size: &str,
    advice: &str,
) -> crate::Error {
    match e {
        crate::Error::Limit {
            kernel,
            argument: arg,
            limit,
            value,
            max,
        } => crate::Error::arg(
            what,
            argument,
            format!(
                "{size} needs a buffer of {value} bytes (`{arg}` of {kernel}), over this \
                 adapter's {limit} of {max} bytes: {advice}"
            ),
        ),
        other => other,
    }
}
