//! The one front-end pipeline: camera images and an instruction become the
//! policy's VL hidden states (Qwen3-VL) and, with a bundle, its condition
//! latent (the Wan2.2 VAE encoder), recorded in front of the policy call in
//! its command buffer (SPEC section 11).
//!
//! - [`request`]: one observation prepared on the host ([`FrontRequest`]).
//! - [`front`]: [`FrontEnd`], the models, their plans per shape and slot,
//!   and the [`cache`] of results; every caller goes through
//!   [`FrontEnd::run`] (the server's batches through [`FrontEnd::call`]).
//! - [`bundle`]: [`Pipeline`] (a policy behind a front end, one observation
//!   per call: `ewam infer --vl`, `--bundle`, the demo, `ewam bench
//!   --bundle`) and [`BundleEngine`] (a bundle directory's pipeline and its
//!   VAE decoder).

pub mod bundle;
pub mod cache;
pub mod front;
pub mod request;

pub use bundle::{
    check_arrays, timed_pass, BundleEngine, BundleOptions, BundleProfile, BundleTiming,
    Observation, Pipeline,
};
pub use cache::HiddenCache;
pub use front::{FrontCounts, FrontEnd, FrontPass, Vae};
pub use request::{CacheKey, CondInput, FrontRequest};
