//! ewam-wgpu: a portable wgpu inference engine for EWAM-style world-action
//! robot policies.
//!
//! Layers, bottom up (see `docs/ARCHITECTURE.md`):
//! - [`ewam_kernels`]: WGSL kernels with launchers, CPU references, tolerances;
//! - [`context`]: adapter, device, pipeline cache, error capture;
//! - [`tensor`]: GPU tensors, upload/download, buffer pool;
//! - [`model`]: configuration, tensor schema, weights files;
//! - [`io`]: inputs and outputs files; [`flow`]: schedule and RTC;
//! - [`call`]: call options and outputs; [`reference`]: the CPU reference model;
//! - [`graph`]: the model-agnostic graph layer (symbolic buffers, typed
//!   launches, liveness, resolution into dispatch lists);
//! - [`models`]: the models on the graph layer: [`models::ewam`] (typed
//!   weights, joint-attention layout, block, forward, plans, calls, [`Engine`])
//!   [`models::qwen3vl`] (the VL front end, SPEC section 11) and
//!   [`models::wan_vae`] (the Wan2.2 VAE encoder and decoder);
//! - [`frontend`]: the commands that run the front end (`ewam vl`,
//!   `ewam infer --vl`, `ewam infer --bundle [--future-png]`, `ewam vae
//!   encode`, `ewam vae decode`) and the PNG writers;
//! - [`bundle`]: a bundle directory's parts and their agreement;
//!   [`pipeline`]: [`pipeline::BundleEngine`], a bundle's VAE encoder,
//!   Qwen3-VL and policy in one submission per call;
//! - [`demo`]: `ewam demo`, pixels to actions on a random `small` bundle;
//!   [`bench`], [`bench_vl`], [`bench_bundle`]: `ewam bench` (and `--vl`,
//!   `--bundle`) and `ewam bench-vl`;
//! - [`analysis`], [`probe`], [`plot`]: attention-routing analysis, `ewam probe`
//!   and its pictures;
//! - [`serve`]: `ewam serve`, the openpi-compatible WebSocket policy server;
//! - [`outfile`]: which output paths a writing command may replace;
//! - [`cli`]: the `ewam` command line.
pub mod analysis;
pub mod bundle;
pub mod cache;
pub mod commands;
pub mod context;
pub mod files;
pub mod graph;
pub mod images;
pub mod math;
pub mod models;
pub mod pipeline;
pub mod serve;
pub mod tensor;
pub mod tune;

pub use context::Context;
pub use ewam_kernels as kernels;
pub use ewam_kernels::{Error, Result};
pub use models::ewam::{Engine, Plan, PlanOptions, PlanShape, DEFAULT_MAX_STEPS};
