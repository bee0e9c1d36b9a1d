//! [`FrontEnd`]: the one composition of Qwen3-VL (and, with a bundle, the
//! Wan2.2 VAE encoder) in front of a policy call, used by `ewam infer --vl`
//! and `--bundle`, the demo, `ewam bench --bundle` and `ewam serve --vl` /
//! `--bundle`.
//!
//! A call hands it the [`FrontRequest`]s of its samples (batch order); per
//! sample the front end finds where the hidden states (and the condition
//! latent) come from: the [`HiddenCache`], an earlier sample of the same
//! call with the same key, or a plan that computes them. It uploads the
//! computing plans' inputs, records their dispatches into a [`FrontPass`]
//! (the VAE's first, then Qwen3-VL's), hands that to the caller's policy
//! call (one submission: [`FrontPass::front`]; or timed part by part), and
//! caches the results of the samples the call accepted.
//!
//! **Plans** come from the engines' own [`crate::graph::PlanCache`]s, keyed
//! by shape and slot: a plan owns its tables and activations, so the `k`-th
//! sample of one shape in a call runs on slot `k` (the VAE encodes every
//! image at the canvas size, so its slot `k` serves the call's `k`-th
//! encoded image). The front end reserves room in those caches for
//! `max(POOL_PLANS, max_batch)` plans. It holds the plans of a call for the
//! whole call, locked VAE first, then Qwen3-VL's in (shape, slot) order,
//! then the policy's, so concurrent callers serialise per plan and never
//! deadlock.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use ewam_kernels::{Dispatch, Error, Result, Tensor};

use super::cache::HiddenCache;
use super::request::FrontRequest;
use crate::context::Context;
use crate::images::Rgb8;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{CallTiming, Engine, Front, PlanOptions};
use crate::models::qwen3vl::engine::{VlEngine, VlPlan};
use crate::models::qwen3vl::forward::VlShape;
use crate::models::wan_vae::config::WanVaeConfig;
use crate::models::wan_vae::engine::{EncPlan, VaeEncoder};
use crate::models::wan_vae::reference::Feature;

/// Default `--vl-cache` (entries).
pub const DEFAULT_VL_CACHE: usize = 8;
/// Default bound of the cache's bytes (1 GiB).
pub const DEFAULT_VL_CACHE_BYTES: u64 = 1 << 30;
/// Plans of each front-end model kept cached (at least `max_batch`).
pub const POOL_PLANS: usize = 16;

/// A call's per-sample results, as [`crate::Plan::run_each_front`] gives them.
pub type CallResult = (Outputs, CallTiming, Vec<Result<()>>);

/// A bundle's VAE encoder and the canvas `(height, width)` every image is
/// encoded at.
pub struct Vae {
    pub enc: Arc<VaeEncoder>,
    pub canvas: (usize, usize),
}

impl Vae {
    /// Build slot 0's plan and run it once on a mid-grey canvas (compiling
    /// its pipelines before a server reports ready).
    pub fn warm_up(&self, ctx: &Context) -> Result<()> {
        let (h, w) = self.canvas;
        let plan = self.enc.plan_slot(ctx, h, w, 0)?;
        let plan = plan.lock().map_err(|_| poisoned("VAE"))?;
        self.enc.run(ctx, &plan, &Feature::zeros(3, h, w))?;
        Ok(())
    }

    /// What the host needs to prepare an image for it.
    pub fn host(&self) -> (&WanVaeConfig, (usize, usize)) {
        (&self.enc.cfg, self.canvas)
    }
}

/// Where one sample of a call gets its hidden states (and condition latent).
#[derive(Clone)]
enum Source {
    Cached(Tensor, Option<Tensor>),
    /// Computed by Qwen3-VL's plan `(shape, slot)`, and by the VAE's plan of
    /// slot `vae` when the sample needs its condition latent.
    Plan(VlShape, usize, Option<usize>),
    /// The same key as an earlier sample of the call: its result.
    Same(usize),
}

/// Per call: VL samples computed and taken from the cache, and condition
/// latents the VAE encoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrontCounts {
    pub computed: usize,
    pub cached: usize,
    pub encoded: usize,
}

/// A call's front end, recorded and its inputs uploaded: the launches of
/// the computing plans and where every sample's results are.
pub struct FrontPass<'a> {
    /// The VAE encoder's launches (samples in order).
    pub vae: Vec<&'a Dispatch>,
    /// Qwen3-VL's launches (samples in order).
    pub vl: Vec<&'a Dispatch>,
    /// Per sample its hidden states `[L, N, D]` f32.
    pub hidden: Vec<Tensor>,
    /// Per sample its condition latent `[1, z, h, w]` f32, when the VAE
    /// makes them; empty otherwise.
    pub cond: Vec<Tensor>,
}

impl<'a> FrontPass<'a> {
    /// The front end in the policy's submission: the VAE's launches, then
    /// Qwen3-VL's, then the copies into the plan's inputs.
    pub fn front(&self) -> Front<'a> {
        Front {
            dispatches: self.vae.iter().chain(&self.vl).copied().collect(),
            hidden: self.hidden.clone(),
            cond: self.cond.clone(),
        }
    }

    /// Where sample `i`'s non-finite policy outputs came from when its front
    /// end already was: its hidden states (or condition latent) read back
    /// and checked, an error naming that output (`None` when they are
    /// finite). Run only on a sample whose call failed its checks.
    pub fn non_finite_source(&self, ctx: &Context, i: usize) -> Option<Error> {
        let parts = [
            ("vl.hidden", "Qwen3-VL"),
            ("video.cond_latent", "the VAE encoder"),
        ];
        let tensors = [self.hidden.get(i), self.cond.get(i)];
        for ((name, model), t) in parts.iter().zip(tensors) {
            let values = t.and_then(|t| ctx.download(t).ok())?;
            let what = format!("the front end ({model}), sample {i}");
            if let Err(e) = crate::math::check_finite(&what, name, &values) {
                return Some(e);
            }
        }
        None
    }

    /// Only the results (the launches ran in submissions of their own).
    pub fn results(&self) -> Front<'a> {
        Front {
            dispatches: Vec::new(),
            hidden: self.hidden.clone(),
            cond: self.cond.clone(),
        }
    }
}

fn poisoned(what: &str) -> Error {
    Error::Internal(format!("{what} plan lock poisoned"))
}

/// Qwen3-VL, the optional VAE encoder and the cache of their results.
pub struct FrontEnd {
    pub vl: Arc<VlEngine>,
    /// A bundle's VAE: the condition latent is computed too.
    pub vae: Option<Vae>,
    cache: Mutex<HiddenCache>,
    tick: AtomicU64,
}

impl FrontEnd {
    /// The front end of `vl` (and `vae`) for calls of up to `max_batch`
    /// samples, with `cache` ([`HiddenCache::disabled`] for one-off calls).
    pub fn new(
        vl: Arc<VlEngine>,
        vae: Option<Vae>,
        max_batch: usize,
        cache: HiddenCache,
    ) -> FrontEnd {
        let plans = POOL_PLANS.max(max_batch);
        vl.reserve_plans(plans);
        if let Some(v) = &vae {
            v.enc.reserve_plans(max_batch);
        }
        FrontEnd {
            vl,
            vae,
            cache: Mutex::new(cache),
            tick: AtomicU64::new(0),
        }
    }

    /// Prepare one observation: `images` in prompt order (the first is the
    /// camera image, also the VAE's when there is one) and the instruction.
    pub fn request(&self, images: Vec<Rgb8>, prompt: &str) -> Result<FrontRequest> {
        FrontRequest::new(&self.vl, self.vae.as_ref().map(Vae::host), images, prompt)
    }

    /// One policy call on `inputs` (stacked batch, `vl_hidden` empty) whose
    /// sample `i` reads the front-end results of `reqs[i]`, in one
    /// submission; one verdict per sample (only accepted samples are cached).
    pub fn call(
        &self,
        engine: &Engine,
        inputs: &Inputs,
        call: &CallOptions,
        options: PlanOptions,
        reqs: &[&FrontRequest],
    ) -> Result<(CallResult, FrontCounts)> {
        self.run(&engine.ctx, reqs, |pass| {
            inputs.check(engine.config())?;
            let shape = engine.shape_for(inputs, call);
            let plan = engine.plan(shape, options.with_env())?;
            let mut plan = plan.lock().map_err(|_| poisoned("policy"))?;
            let mut result = plan.run_each_front(&engine.ctx, inputs, call, Some(&pass.front()))?;
            // A failed sample whose front end went non-finite is named by it.
            for (i, verdict) in result.2.iter_mut().enumerate() {
                if verdict.is_err() {
                    if let Some(e) = pass.non_finite_source(&engine.ctx, i) {
                        *verdict = Err(e);
                    }
                }
            }
            let ok = result.2.iter().map(Result::is_ok).collect();
            Ok((result, ok))
        })
    }

    /// The front end of one call: find each sample's source, lock and
    /// upload the computing plans, and hand the recorded [`FrontPass`] to
    /// `policy`, which runs the call and says which samples' results may be
    /// cached.
    pub fn run<R>(
        &self,
        ctx: &Context,
        reqs: &[&FrontRequest],
        policy: impl FnOnce(&FrontPass<'_>) -> Result<(R, Vec<bool>)>,
    ) -> Result<(R, FrontCounts)> {
        let tick = self.tick.fetch_add(1, Ordering::Relaxed) + 1;
        let sources = self.assign(reqs, tick)?;
        let plans = self.plans(ctx, &sources)?;
        let locked = plans.lock()?;
        let pass = self.record(ctx, reqs, &sources, &locked)?;
        let (result, ok) = policy(&pass)?;
        let counts = FrontCounts {
            computed: sources
                .iter()
                .filter(|s| matches!(s, Source::Plan(..)))
                .count(),
            cached: sources
                .iter()
                .filter(|s| matches!(s, Source::Cached(..)))
                .count(),
            encoded: sources
                .iter()
                .filter(|s| matches!(s, Source::Plan(_, _, Some(_))))
                .count(),
        };
        let fresh = sources
            .iter()
            .enumerate()
            .filter(|(i, s)| matches!(s, Source::Plan(..)) && ok.get(*i) == Some(&true));
        let mut cache = self.cache.lock().map_err(|_| poisoned("front-end cache"))?;
        for (i, _) in fresh {
            // A failed copy costs only the cache entry.
            let cond = pass.cond.get(i);
            if let Err(e) = cache.insert(ctx, &reqs[i].key, &pass.hidden[i], cond, tick) {
                eprintln!("ewam: caching front-end results: {e}");
            }
        }
        Ok((result, counts))
    }

    /// Each sample's source: the cache, an earlier sample, or a plan slot.
    fn assign(&self, reqs: &[&FrontRequest], tick: u64) -> Result<Vec<Source>> {
        let encode = reqs.iter().any(|r| r.cond.is_some());
        if reqs.iter().any(|r| r.cond.is_some() != encode) {
            return Err(Error::Internal(
                "a call mixing observations with and without a precomputed condition latent".into(),
            ));
        }
        if encode && self.vae.is_none() {
            return Err(Error::Internal(
                "a condition latent to encode on a front end without a VAE".into(),
            ));
        }
        let mut cache = self.cache.lock().map_err(|_| poisoned("front-end cache"))?;
        let mut sources = Vec::with_capacity(reqs.len());
        let mut slots: Vec<(&VlShape, usize)> = Vec::new();
        let mut vae_slots = 0;
        for (i, r) in reqs.iter().enumerate() {
            if let Some(j) = reqs[..i].iter().position(|p| p.key == r.key) {
                sources.push(Source::Same(j));
                continue;
            }
            if let Some((h, c)) = cache.get(&r.key, encode, tick) {
                sources.push(Source::Cached(h, c.filter(|_| encode)));
                continue;
            }
            let vae = encode.then(|| {
                vae_slots += 1;
                vae_slots - 1
            });
            let shape = &r.request.shape;
            let slot = match slots.iter_mut().find(|(s, _)| *s == shape) {
                Some((_, n)) => {
                    *n += 1;
                    *n - 1
                }
                None => {
                    slots.push((shape, 1));
                    0
                }
            };
            sources.push(Source::Plan(shape.clone(), slot, vae));
        }
        Ok(sources)
    }

    /// The plans the computing samples need (built on first use), VAE slots
    /// ascending and Qwen3-VL's in `(shape, slot)` order: the lock order.
    fn plans(&self, ctx: &Context, sources: &[Source]) -> Result<CallPlans> {
        let mut vl_keys: Vec<(VlShape, usize)> = Vec::new();
        let mut encoded = 0;
        for s in sources {
            if let Source::Plan(shape, slot, vae) = s {
                vl_keys.push((shape.clone(), *slot));
                encoded += usize::from(vae.is_some());
            }
        }
        vl_keys.sort();
        let vae = match &self.vae {
            Some(v) => {
                let (h, w) = v.canvas;
                (0..encoded)
                    .map(|k| v.enc.plan_slot(ctx, h, w, k))
                    .collect::<Result<Vec<_>>>()?
            }
            None => Vec::new(),
        };
        let vl = vl_keys
            .iter()
            .map(|(shape, slot)| self.vl.plan_slot(ctx, shape, *slot))
            .collect::<Result<Vec<_>>>()?;
        Ok(CallPlans { vae, vl, vl_keys })
    }

    /// Upload the computing samples' inputs and collect the pass.
    fn record<'a>(
        &self,
        ctx: &Context,
        reqs: &[&FrontRequest],
        sources: &[Source],
        locked: &'a Locked<'_>,
    ) -> Result<FrontPass<'a>> {
        let mut pass = FrontPass {
            vae: Vec::new(),
            vl: Vec::new(),
            hidden: Vec::with_capacity(sources.len()),
            cond: Vec::new(),
        };
        for (r, s) in reqs.iter().zip(sources) {
            let (t, c) = match s {
                Source::Cached(t, c) => (t.clone(), c.clone()),
                Source::Same(j) => (pass.hidden[*j].clone(), pass.cond.get(*j).cloned()),
                Source::Plan(shape, slot, vae_slot) => {
                    let p = locked.vl(shape, *slot)?;
                    p.upload(ctx, &self.vl.cfg, &r.request)?;
                    pass.vl.extend(p.dispatches());
                    let c = match (vae_slot, &r.cond) {
                        (Some(k), Some(input)) => {
                            let e = locked.vae.get(*k).ok_or_else(|| {
                                Error::Internal("VAE plan missing from the call's plans".into())
                            })?;
                            e.upload(ctx, &input.image)?;
                            pass.vae.extend(e.dispatches());
                            Some(e.cond()?)
                        }
                        _ => None,
                    };
                    (p.hidden()?, c)
                }
            };
            pass.hidden.push(t);
            pass.cond.extend(c);
        }
        if !pass.cond.is_empty() && pass.cond.len() != pass.hidden.len() {
            return Err(Error::Internal(format!(
                "{} condition latents for {} samples",
                pass.cond.len(),
                pass.hidden.len()
            )));
        }
        Ok(pass)
    }
}

/// The plans of one call, held (so no cache drops them) until it ends.
struct CallPlans {
    vae: Vec<Arc<Mutex<EncPlan>>>,
    vl: Vec<Arc<Mutex<VlPlan>>>,
    /// `vl[i]`'s key, sorted.
    vl_keys: Vec<(VlShape, usize)>,
}

impl CallPlans {
    /// Lock every plan in the lock order.
    fn lock(&self) -> Result<Locked<'_>> {
        let vae = self
            .vae
            .iter()
            .map(|p| p.lock().map_err(|_| poisoned("VAE")))
            .collect::<Result<Vec<_>>>()?;
        let vl = self
            .vl
            .iter()
            .map(|p| p.lock().map_err(|_| poisoned("VL")))
            .collect::<Result<Vec<_>>>()?;
        Ok(Locked {
            vae,
            vl,
            keys: &self.vl_keys,
        })
    }
}

/// [`CallPlans`] locked.
struct Locked<'a> {
    vae: Vec<MutexGuard<'a, EncPlan>>,
    vl: Vec<MutexGuard<'a, VlPlan>>,
    keys: &'a [(VlShape, usize)],
}

impl Locked<'_> {
    fn vl(&self, shape: &VlShape, slot: usize) -> Result<&VlPlan> {
        let i = self
            .keys
            .iter()
            .position(|(s, k)| s == shape && *k == slot)
            .ok_or_else(|| Error::Internal("VL plan missing from the call's plans".into()))?;
        Ok(&self.vl[i])
    }
}
