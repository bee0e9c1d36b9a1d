//! The model's host side: configuration, the tensor schema, weights files.
//!
//! - [`bounds`]: upper bounds of every config field and call-shape size;
//! - [`config`]: SPEC section 2, parsed from the `ewam.config` metadata, presets;
//! - [`schema`]: every tensor (name, shape) a config implies (SPEC section 5);
//! - [`strict`]: the strict schema check all checkpoint loaders share;
//! - [`weights`]: the streaming reader, the host weights of the CPU reference
//!   and the random-weights writer;
//! - [`device`]: the weights uploaded to the GPU as stored;
//! - [`finite`]: the scan of a checkpoint for NaN and Inf (`ewam check-weights`).

pub mod bounds;
pub mod config;
pub mod device;
pub mod finite;
pub mod schema;
pub mod strict;
pub mod weights;

pub use config::{
    ActionConfig, ActionRope, ConditionAttention, Config, VideoConfig, VlConfig, VlRope,
};
pub use device::DeviceWeights;
pub use schema::{schema, Init, TensorSpec};
pub use weights::{init_weights, TensorInfo, WeightFile, Weights};
