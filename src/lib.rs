//! ewam-wgpu: a portable wgpu inference engine for EWAM-style world-action
//! robot policies.
//!
//! Layers, bottom up (see `docs/ARCHITECTURE.md`, "The house"):
//! - [`ewam_kernels`]: WGSL kernels with launchers, CPU references,
//!   tolerances; it names no model;
//! - [`context`]: adapter, device, the one default-precision rule, pipeline
//!   cache, error capture; [`tensor`]: GPU tensors, upload/download;
//! - [`files`]: named arrays files, safetensors reading and writing, the
//!   strict checkpoint reader, which output paths a command may replace;
//!   [`math`]: the CPU math the references share; [`images`]: RGB images,
//!   resizing, the VAE canvas and synthetic images; [`cache`]: the cache
//!   directory; [`tune`]: the autotuner;
//! - [`graph`]: the model-agnostic graph layer (symbolic buffers, typed
//!   launches, liveness, resolution into dispatch lists, the plan cache);
//! - [`models`]: one folder per model: [`models::ewam`] (configuration,
//!   schema, weights, CPU reference, inputs, calls, flow, forward, plans,
//!   [`Engine`]), [`models::qwen3vl`] (the VL front end, SPEC section 11) and
//!   [`models::wan_vae`] (the Wan2.2 VAE encoder and decoder);
//! - [`bundle`]: a bundle directory's parts and their agreement;
//!   [`pipeline`]: the one front-end pipeline (Qwen3-VL and the VAE encoder
//!   in front of a policy call, its plans and cache), used by the commands,
//!   the demo, the bench and the server;
//! - [`analysis`]: attention-routing analysis, the probe and its pictures;
//! - [`serve`]: the openpi-compatible WebSocket policy server;
//! - [`commands`]: the `ewam` command line, a file per command; no library
//!   module imports it.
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
