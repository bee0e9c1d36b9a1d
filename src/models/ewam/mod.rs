//! The EWAM policy: its host side (configuration [`config`], the tensor
//! schema [`schema`], size [`bounds`], the checkpoint reader and writer
//! [`checkpoint`], the NaN/Inf scan [`finite`]), the call's contract
//! ([`call`], the attention sources and visibility table [`visibility`],
//! inputs and outputs files [`io`], the flow schedule and RTC [`flow`]), the
//! CPU reference ([`reference`]), and on the GPU: the weights
//! as uploaded ([`device`]) and typed ([`weights`]), the joint-attention
//! layout ([`layout`]), one block ([`block`]), the call's phases
//! ([`forward`]), the resolved plan ([`plan`]), one call on it ([`exec`]),
//! the plan report ([`report`]) and the [`Engine`] that owns the device
//! weights and the plans.

pub mod block;
pub mod bounds;
pub mod call;
pub mod checkpoint;
pub mod config;
pub mod device;
pub mod engine;
pub mod exec;
pub mod flow;
pub mod forward;
pub mod io;
pub mod layout;
pub mod plan;
pub mod reference;
pub mod report;
pub mod schema;
pub mod subtask;
pub mod subtask_forward;
pub mod visibility;
pub mod weights;

pub use checkpoint::{init_weights, TensorInfo, WeightFile, Weights};
pub use config::{
    ActionConfig, ActionRope, AttentionMask, ConditionAttention, Config, SubtaskConfig,
    VideoConfig, VlConfig, VlRope,
};
pub use device::DeviceWeights;
pub use engine::{Engine, DEFAULT_MAX_STEPS};
pub use exec::{CallProfile, CallTiming, Front, Profile, TimingSource};
pub use layout::PlanShape;
pub use plan::{FlowVariant, Plan, PlanOptions};
pub use report::PlanReport;
pub use schema::{schema, Init, TensorSpec};
