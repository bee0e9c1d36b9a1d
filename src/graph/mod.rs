//! The graph executor: plans (buffers placed by liveness, bind groups built
//! once) and the per-call recording of all steps into one submission.
//!
//! [`Engine`] owns the context, the device weights and the plans built so
//! far (one per batch size, VL length, text length and plan options).

pub mod arena;
pub mod exec;
pub mod plan;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

pub use exec::CallTiming;
pub use plan::{Plan, PlanOptions, PlanShape};

use crate::call::{CallOptions, Outputs};
use crate::context::Context;
use crate::io::Inputs;
use crate::model::{Config, DeviceWeights, WeightFile};
use crate::Result;

/// Default step capacity of a plan; calls with more steps get a larger plan.
pub const DEFAULT_MAX_STEPS: usize = 16;

/// A loaded model ready to serve calls on one device.
pub struct Engine {
    pub ctx: Context,
    pub weights: DeviceWeights,
    plans: Mutex<HashMap<(PlanShape, PlanOptions), Arc<Plan>>>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("adapter", &self.ctx.describe())
            .finish()
    }
}

impl Engine {
    /// Upload the weights of `file` to `ctx`'s device.
    pub fn new(ctx: Context, file: &WeightFile, progress: bool) -> Result<Engine> {
        let weights = DeviceWeights::upload(&ctx, file, progress)?;
        Ok(Engine {
            ctx,
            weights,
            plans: Mutex::new(HashMap::new()),
        })
    }

    pub fn config(&self) -> &Config {
        &self.weights.config
    }

    /// The plan for this shape (built on first use).
    pub fn plan(&self, shape: PlanShape, options: PlanOptions) -> Result<Arc<Plan>> {
        let mut plans = self
            .plans
            .lock()
            .map_err(|_| crate::Error::Internal("plan cache poisoned".into()))?;
        if let Some(p) = plans.get(&(shape, options)) {
            return Ok(p.clone());
        }
        let p = Arc::new(Plan::new(&self.ctx, &self.weights, shape, options)?);
        plans.insert((shape, options), p.clone());
        Ok(p)
    }

    /// The plan shape a call on `inputs` needs.
    pub fn shape_for(&self, inputs: &Inputs, call: &CallOptions) -> PlanShape {
        PlanShape {
            batch: inputs.batch,
            vl_tokens: inputs.vl_tokens,
            text_len: inputs.text_len,
            max_steps: call.steps.max(DEFAULT_MAX_STEPS),
        }
    }

    /// One policy call.
    pub fn run(&self, inputs: &Inputs, call: &CallOptions) -> Result<Outputs> {
        self.run_with(inputs, call, PlanOptions::default())
            .map(|(o, _)| o)
    }

    /// One policy call with plan options, returning host timings too.
    pub fn run_with(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
    ) -> Result<(Outputs, CallTiming)> {
        inputs.check(self.config())?;
        let plan = self.plan(self.shape_for(inputs, call), options)?;
        plan.run(&self.ctx, inputs, call)
    }
}
