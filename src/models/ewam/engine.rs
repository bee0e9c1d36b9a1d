//! [`Engine`]: a loaded model on one device and the plans built so far.

use std::sync::{Arc, Mutex};

use super::exec::CallTiming;
use super::layout::PlanShape;
use super::plan::{Plan, PlanOptions};
use crate::context::Context;
use crate::graph::PlanCache;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::models::ewam::config::{SUBTASK_EMBED, SUBTASK_HEAD};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{Config, DeviceWeights, WeightFile};
use crate::Result;

/// The Qwen3-VL checkpoint's token embedding and untied head.
const VL_EMBED: &str = "model.language_model.embed_tokens.weight";
const VL_HEAD: &str = "lm_head.weight";

/// Default step capacity of a plan; calls with more steps get a larger plan.
pub const DEFAULT_MAX_STEPS: usize = 16;

/// A plan shared by the engine's callers; a call locks it (it rewrites the
/// plan's buffers), so calls on one shape run one at a time.
pub type SharedPlan = Arc<Mutex<Plan>>;

/// Plans an engine keeps: beyond this, the least recently used plan that no
/// caller holds is dropped ([`PlanCache`]; a server that sees many VL
/// lengths would otherwise keep one plan per length and batch size forever).
pub const MAX_PLANS: usize = 32;

type PlanKey = (PlanShape, PlanOptions);

/// A loaded model ready to serve calls on one device.
pub struct Engine {
    pub ctx: Context,
    pub weights: DeviceWeights,
    plans: PlanCache<PlanKey, Mutex<Plan>>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("adapter", &self.ctx.describe())
            .finish()
    }
}

fn poisoned<T>(_: T) -> crate::Error {
    crate::Error::Internal("a call panicked while holding the plan".into())
}

impl Engine {
    /// Upload the weights of `file` to `ctx`'s device.
    pub fn new(ctx: Context, file: &WeightFile, progress: bool) -> Result<Engine> {
        let weights = DeviceWeights::upload(&ctx, file, progress)?;
        Ok(Engine {
            ctx,
            weights,
            plans: PlanCache::new("EWAM", MAX_PLANS),
        })
    }

    pub fn config(&self) -> &Config {
        &self.weights.config
    }

    /// A subtask decoder without its own embedding reads the Qwen3-VL
    /// checkpoint's (SPEC section 12): its `embed_tokens` as the token
    /// embedding, and its `lm_head` (untied) or `embed_tokens` (tied) as
    /// the output head; the vocabulary must hold the decoder's start and
    /// end ids. Nothing changes for models without a decoder or with their
    /// own embedding. Drops the plans built so far.
    pub fn attach_vl(&mut self, vl: &crate::models::qwen3vl::engine::VlEngine) -> Result<()> {
        let Some(sub) = &self.weights.config.subtask else {
            return Ok(());
        };
        if self.weights.opt(SUBTASK_EMBED).is_some() {
            return Ok(());
        }
        let what = "the Qwen3-VL checkpoint's embedding";
        sub.check_vocab(vl.cfg.text.vocab_size, what)?;
        let embed = vl.tensor(VL_EMBED)?.clone();
        let head = if vl.cfg.tie_word_embeddings {
            None
        } else {
            Some(vl.tensor(VL_HEAD)?.clone())
        };
        self.weights.insert(SUBTASK_EMBED, embed);
        if let Some(h) = head {
            self.weights.insert(SUBTASK_HEAD, h);
        }
        self.plans = PlanCache::new("EWAM", MAX_PLANS);
        Ok(())
    }

    /// Run the same weights under another joint-attention mask (the
    /// tensors of both masks are the same, SPEC section 8); drops every
    /// plan built so far. For comparing the masks on one upload (`ewam
    /// bench --attention-mask both`).
    pub fn set_attention_mask(&mut self, mask: crate::models::ewam::AttentionMask) {
        if self.weights.config.attention_mask != mask {
            self.weights.config.attention_mask = mask;
            self.plans = PlanCache::new("EWAM", MAX_PLANS);
        }
    }

    /// A new plan for this shape, not cached (benchmarks of the build).
    pub fn build_plan(&self, shape: PlanShape, options: PlanOptions) -> Result<Plan> {
        Plan::new(&self.ctx, &self.weights, shape, options)
    }

    /// The plan for this shape (built on first use).
    /// At most [`MAX_PLANS`] are kept (least recently used, unheld, dropped).
    pub fn plan(&self, shape: PlanShape, options: PlanOptions) -> Result<SharedPlan> {
        self.plans.get_or_build(&(shape, options), || {
            Ok(Mutex::new(self.build_plan(shape, options)?))
        })
    }

    /// Plans currently cached.
    pub fn plan_count(&self) -> usize {
        self.plans.len()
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

    /// One policy call with plan options, returning host timings too; a
    /// non-finite output is an [`crate::Error::NonFinite`].
    pub fn run_with(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
    ) -> Result<(Outputs, CallTiming)> {
        let (out, timing, checks) = self.run_each(inputs, call, options)?;
        super::exec::merge_checks(checks)?;
        Ok((out, timing))
    }

    /// One policy call whose VL hidden states come from a front end recorded
    /// first in the same submission (`inputs.vl_hidden` is then empty).
    pub fn run_front(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
        front: &super::Front<'_>,
    ) -> Result<(Outputs, CallTiming)> {
        inputs.check(self.config())?;
        let plan = self.plan(self.shape_for(inputs, call), options.with_env())?;
        let mut plan = plan.lock().map_err(poisoned)?;
        plan.run_with_front(&self.ctx, inputs, call, front)
    }

    /// [`Engine::run_front`] measured by parts ([`Plan::run_profiled_front`]:
    /// GPU timestamps when the adapter has them, else separate host-timed
    /// submissions); outputs are not checked for non-finite values.
    ///
    /// [`Plan::run_profiled_front`]: super::Plan::run_profiled_front
    pub fn run_front_profiled(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
        front: &super::Front<'_>,
        profile: super::Profile,
    ) -> Result<(Outputs, super::CallProfile)> {
        inputs.check(self.config())?;
        let plan = self.plan(self.shape_for(inputs, call), options.with_env())?;
        let mut plan = plan.lock().map_err(poisoned)?;
        plan.run_profiled_front(&self.ctx, inputs, call, profile, Some(front))
    }

    /// One policy call whose non-finite samples do not fail the call: each
    /// sample's check is `Ok` or an [`crate::Error::NonFinite`] naming its
    /// outputs (the server answers the finite samples of a batch). Options
    /// honour `EWAM_CHECK_ACTIVATIONS=1` ([`PlanOptions::with_env`]).
    pub fn run_each(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
    ) -> Result<(Outputs, CallTiming, Vec<Result<()>>)> {
        inputs.check(self.config())?;
        let plan = self.plan(self.shape_for(inputs, call), options.with_env())?;
        let mut plan = plan.lock().map_err(poisoned)?;
        plan.run_each(&self.ctx, inputs, call)
    }
}
