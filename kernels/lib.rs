//! ewam-kernels: the WGSL kernel library of ewam-wgpu.
//!
//! One module per kernel family. Each holds the parameter block, the GPU
//! launcher (`*_gpu`, returning [`gpu::Dispatch`]es with their bind groups
//! built), a plain CPU reference (`*_cpu`) and the tolerance the equivalence
//! tests hold it to. The engine's GPU context implements [`gpu::Gpu`].
//! [`layout::params_layouts`] lists every parameter block's size for the
//! check against its WGSL struct (`tests/params_layout.rs`).

pub mod argmax;
pub mod attention;
pub mod attention_gqa;
pub mod attention_naive;
pub mod attention_wide;
pub mod channel_norm;
pub mod check;
pub mod conv2d;
pub mod coop;
pub mod elementwise;
pub mod embed;
pub mod error;
pub mod flow;
pub mod gather;
pub mod gemm;
pub mod gemm_coop;
pub mod gemm_tune;
pub mod gpu;
pub mod greedy;
pub mod head_rope;
pub mod layout;
pub mod norm;
pub mod patch;
pub mod profiles;
pub mod reduce;
pub mod rng;
pub mod rope;
pub mod shaders;
pub mod shuffle;
pub mod tensor;
pub mod tolerance;
pub mod tune;

pub use error::{Error, GpuErrorKind, Result};
pub use gpu::{Dispatch, Family, Gpu, PipelineKey, Precision, TileInfo};
pub use layout::{params_layouts, ParamsLayout};
pub use tensor::{Dtype, RowMap, Tensor};
pub use tolerance::{Report, Tolerance};
