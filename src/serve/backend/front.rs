//! The GPU worker's front end (`ewam serve --vl DIR`, `--bundle DIR`):
//! Qwen3-VL's dispatches for a batch of pixel observations (and, with a
//! bundle, the Wan2.2 VAE encoder's before them), recorded in front of the
//! policy call in the same command buffer ([`Front`]), and a cache of their
//! results for repeated observations.
//!
//! **VAE** (`--bundle`): every encoding is of the bundle's canvas, so the
//! VAE's plans differ only by slot: [`VaePool`] holds up to `max_batch`
//! [`EncPlan`]s, slot `k` encoding the `k`-th sample of a call that needs
//! one; slot 0 is built and run once at start-up (the warm-up compiles its
//! pipelines), the others on first use. The VAE's dispatches come first in
//! the front end's pass, then Qwen3-VL's; [`Front::cond`] carries each
//! sample's condition latent into the plan's `video.cond_latent`.
//!
//! **Plans.** A [`VlPlan`] is specialised to a [`VlShape`] (prompt tokens,
//! image grids) and owns its tables and activations, so two samples of one
//! batch need two plan instances even when their shapes agree: the pool
//! keeps one plan per `(shape, slot)`, slot `k` serving the `k`-th sample of
//! that shape in a batch. Plans are built on first use ([`VlEngine::build_plan`])
//! and the least recently used are dropped beyond `max(POOL_PLANS, max_batch)`.
//!
//! **Cache.** The VL result depends only on the instruction and the image
//! bytes ([`CacheKey`], compared byte for byte, never by a hash alone), the
//! condition latent only on the camera image's bytes (part of the same key):
//! an entry holds the hidden states and, when the VAE computed it, the
//! condition latent (a sample that needs the latent and finds an entry
//! without one is a miss; its result replaces the entry). A sample whose
//! key is cached contributes no dispatches, only its cached `[L, N, D]`
//! tensor to [`Front::hidden`] (and `[1, z, h, w]` to [`Front::cond`]); two
//! samples of one batch with the same key share one computation. After the call every computed sample
//! whose outputs were finite is copied on the device (`copy_buffer_to_buffer`,
//! its own submission right after the call, before anything rewrites the
//! plan) into a buffer of its own. The cache holds at most `entries` results
//! and `bytes` bytes (device hidden states plus the host copies of the keys);
//! the least recently used go first; `entries = 0` disables it. A cached
//! answer is the computed one bit for bit: the policy reads the same values.
//! A call's VAE plan slots are rewritten by the next call, so cached latents
//! are copies, like the hidden states.

use std::collections::HashMap;
use std::sync::Arc;

use ewam_kernels::{Dtype, Error, Result, Tensor};

use super::pixels::{CacheKey, FrontRequest};
use crate::context::Context;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{CallTiming, Engine, Front, PlanOptions};
use crate::models::qwen3vl::engine::{VlEngine, VlPlan};
use crate::models::qwen3vl::forward::VlShape;
use crate::models::wan_vae::engine::{EncPlan, VaeEncoder};
use crate::models::wan_vae::reference::Feature;

/// Default `--vl-cache` (entries).
pub const DEFAULT_VL_CACHE: usize = 8;
/// Default bound of the cache's bytes (1 GiB).
pub const DEFAULT_VL_CACHE_BYTES: u64 = 1 << 30;
/// Plans kept in the pool (at least `max_batch`).
pub const POOL_PLANS: usize = 16;

/// A call's per-sample results, as [`crate::Plan::run_each_front`] gives them.
pub type CallResult = (Outputs, CallTiming, Vec<Result<()>>);

struct Pooled {
    plan: VlPlan,
    used: u64,
}

struct Cached {
    hidden: Tensor,
    /// The VAE's condition latent (observations it encoded).
    cond: Option<Tensor>,
    bytes: u64,
    used: u64,
}

/// Hidden states of earlier observations, on the device.
pub struct HiddenCache {
    entries: HashMap<Arc<CacheKey>, Cached>,
    max_entries: usize,
    max_bytes: u64,
    bytes: u64,
}

impl HiddenCache {
    pub fn new(max_entries: usize, max_bytes: u64) -> HiddenCache {
        HiddenCache {
            entries: HashMap::new(),
            max_entries,
            max_bytes,
            bytes: 0,
        }
    }

    /// The cached hidden states of `key` (and its condition latent, which
    /// must be there when `need_cond`), marked used at `tick`.
    fn get(
        &mut self,
        key: &CacheKey,
        need_cond: bool,
        tick: u64,
    ) -> Option<(Tensor, Option<Tensor>)> {
        let e = self.entries.get_mut(key)?;
        if need_cond && e.cond.is_none() {
            return None;
        }
        e.used = tick;
        Some((e.hidden.clone(), e.cond.clone()))
    }

    /// Copy `src` (`[L, N, D]` f32) and `cond` (`[1, z, h, w]` f32) into new
    /// buffers kept under `key`, dropping the least recently used entries to
    /// stay within the bounds. An entry without a condition latent is
    /// replaced by one with it.
    fn insert(
        &mut self,
        ctx: &Context,
        key: &Arc<CacheKey>,
        src: &Tensor,
        cond: Option<&Tensor>,
        tick: u64,
    ) -> Result<()> {
        let bytes = src.byte_size() + cond.map_or(0, Tensor::byte_size) + key.bytes() as u64;
        if self.max_entries == 0 || bytes > self.max_bytes {
            return Ok(());
        }
        if let Some(e) = self.entries.get(key) {
            if e.cond.is_some() || cond.is_none() {
                return Ok(());
            }
            let old = e.bytes;
            self.entries.remove(key);
            self.bytes -= old;
        }
        while !self.entries.is_empty()
            && (self.entries.len() >= self.max_entries || self.bytes + bytes > self.max_bytes)
        {
            self.evict_oldest();
        }
        let mut enc = ctx.encoder("front-end cache copy");
        let mut copy = |label: &str, t: &Tensor| -> Result<Tensor> {
            let dst = ctx.empty(label, &t.shape, Dtype::F32)?;
            enc.copy_buffer_to_buffer(&t.buffer, t.offset, &dst.buffer, 0, t.byte_size());
            Ok(dst)
        };
        let hidden = copy("vl cache", src)?;
        let cond = cond.map(|c| copy("cond latent cache", c)).transpose()?;
        ctx.submit_wait("front-end cache copy", enc)?;
        self.bytes += bytes;
        let entry = Cached {
            hidden,
            cond,
            bytes,
            used: tick,
        };
        self.entries.insert(key.clone(), entry);
        Ok(())
    }

    fn evict_oldest(&mut self) {
        let oldest = self.entries.iter().min_by_key(|(_, e)| e.used);
        if let Some(k) = oldest.map(|(k, _)| k.clone()) {
            if let Some(e) = self.entries.remove(&k) {
                self.bytes -= e.bytes;
            }
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Bytes held (device hidden states plus host keys).
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}

/// Where one sample of a batch gets its hidden states (and condition latent).
#[derive(Clone)]
enum Source {
    Cached(Tensor, Option<Tensor>),
    /// Computed by the pool's plan `(shape, slot)`, and by the VAE pool's
    /// plan `vae` when the sample needs its condition latent.
    Plan(VlShape, usize, Option<usize>),
    /// The same key as an earlier sample of the batch: its result.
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

/// A bundle's VAE encoder with its plans, all of the canvas size: slot `k`
/// encodes the `k`-th sample of a call that needs a condition latent.
pub struct VaePool {
    pub enc: Arc<VaeEncoder>,
    /// `(height, width)` of every encoded image.
    pub canvas: (usize, usize),
    plans: Vec<EncPlan>,
    max_plans: usize,
}

impl VaePool {
    /// The pool of `enc` for `canvas`, with slot 0 built and run once on a
    /// mid-grey canvas (compiling its pipelines before the server is ready);
    /// at most `max_batch` plans.
    pub fn new(
        ctx: &Context,
        enc: Arc<VaeEncoder>,
        canvas: (usize, usize),
        max_batch: usize,
    ) -> Result<VaePool> {
        let plan = enc.build_plan(ctx, canvas.0, canvas.1)?;
        let grey = Feature::zeros(3, canvas.0, canvas.1);
        enc.run(ctx, &plan, &grey)?;
        Ok(VaePool {
            enc,
            canvas,
            plans: vec![plan],
            max_plans: max_batch.max(1),
        })
    }

    /// Plans built (at most `max_batch`).
    pub fn plans(&self) -> usize {
        self.plans.len()
    }

    /// Build the plans up to slot `k`.
    fn ensure(&mut self, ctx: &Context, k: usize) -> Result<()> {
        if k >= self.max_plans {
            return Err(Error::Internal(format!(
                "VAE slot {k} of a pool of {} (more samples than --max-batch)",
                self.max_plans
            )));
        }
        while self.plans.len() <= k {
            let (h, w) = self.canvas;
            self.plans.push(self.enc.build_plan(ctx, h, w)?);
        }
        Ok(())
    }
}

/// The worker's front end: the models, their plan pools and the cache.
pub struct FrontEnd {
    pub vl: Arc<VlEngine>,
    pool: HashMap<(VlShape, usize), Pooled>,
    max_pool: usize,
    /// A bundle's VAE (`--bundle`), else `None`.
    pub vae: Option<VaePool>,
    pub cache: HiddenCache,
    tick: u64,
}

impl FrontEnd {
    pub fn new(
        vl: Arc<VlEngine>,
        vae: Option<VaePool>,
        max_batch: usize,
        cache: HiddenCache,
    ) -> FrontEnd {
        FrontEnd {
            vl,
            pool: HashMap::new(),
            max_pool: POOL_PLANS.max(max_batch),
            vae,
            cache,
            tick: 0,
        }
    }

    /// One policy call on `inputs` (stacked batch, `vl_hidden` empty) whose
    /// sample `i` reads the VL hidden states of `reqs[i]`.
    pub fn run(
        &mut self,
        engine: &Engine,
        inputs: &Inputs,
        call: &CallOptions,
        reqs: &[&FrontRequest],
    ) -> Result<(CallResult, FrontCounts)> {
        self.tick += 1;
        let ctx = &engine.ctx;
        let sources = self.assign(ctx, reqs)?;
        let (result, fresh) = {
            let front = front_of(&self.pool, self.vae.as_ref(), &self.vl, ctx, reqs, &sources)?;
            let result = run_policy(engine, inputs, call, &front)?;
            let fresh: Vec<(usize, Tensor, Option<Tensor>)> = sources
                .iter()
                .enumerate()
                .filter(|(i, s)| matches!(s, Source::Plan(..)) && result.2[*i].is_ok())
                .map(|(i, _)| (i, front.hidden[i].clone(), front.cond.get(i).cloned()))
                .collect();
            (result, fresh)
        };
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
        for (i, t, c) in fresh {
            // A failed copy costs only the cache entry.
            if let Err(e) = self
                .cache
                .insert(ctx, &reqs[i].key, &t, c.as_ref(), self.tick)
            {
                eprintln!("ewam serve: caching front-end results: {e}");
            }
        }
        self.trim_pool();
        Ok((result, counts))
    }

    /// Each sample's source; the plans the computed ones need are built.
    fn assign(&mut self, ctx: &Context, reqs: &[&FrontRequest]) -> Result<Vec<Source>> {
        let encode = reqs.iter().any(|r| r.cond.is_some());
        if reqs.iter().any(|r| r.cond.is_some() != encode) {
            return Err(Error::Internal(
                "a call mixing observations with and without a precomputed condition latent".into(),
            ));
        }
        let mut sources = Vec::with_capacity(reqs.len());
        let mut slots: HashMap<&VlShape, usize> = HashMap::new();
        let mut vae_slots = 0;
        for (i, r) in reqs.iter().enumerate() {
            if let Some(j) = reqs[..i].iter().position(|p| p.key == r.key) {
                sources.push(Source::Same(j));
                continue;
            }
            if let Some((h, c)) = self.cache.get(&r.key, encode, self.tick) {
                sources.push(Source::Cached(h, c.filter(|_| encode)));
                continue;
            }
            let vae = match (&r.cond, self.vae.as_mut()) {
                (None, _) => None,
                (Some(_), None) => {
                    return Err(Error::Internal(
                        "a condition latent to encode on a server without a VAE".into(),
                    ))
                }
                (Some(_), Some(pool)) => {
                    pool.ensure(ctx, vae_slots)?;
                    vae_slots += 1;
                    Some(vae_slots - 1)
                }
            };
            let shape = &r.request.shape;
            let slot = slots.entry(shape).or_insert(0);
            let k = (shape.clone(), *slot);
            *slot += 1;
            match self.pool.get_mut(&k) {
                Some(p) => p.used = self.tick,
                None => {
                    let plan = self.vl.build_plan(ctx, shape)?;
                    let used = self.tick;
                    self.pool.insert(k.clone(), Pooled { plan, used });
                }
            }
            sources.push(Source::Plan(k.0, k.1, vae));
        }
        Ok(sources)
    }

    /// Drop the least recently used plans beyond the pool's size.
    fn trim_pool(&mut self) {
        while self.pool.len() > self.max_pool {
            let oldest = self.pool.iter().min_by_key(|(_, p)| p.used);
            match oldest.map(|(k, _)| k.clone()) {
                Some(k) => {
                    self.pool.remove(&k);
                }
                None => break,
            }
        }
    }
}

/// Upload the computed samples' tables (and images) and collect the front
/// end of the call: their dispatches (the VAE's first, then Qwen3-VL's), and
/// every sample's hidden states (and condition latent, when the VAE makes
/// them: `cond` is empty otherwise).
fn front_of<'a>(
    pool: &'a HashMap<(VlShape, usize), Pooled>,
    vae: Option<&'a VaePool>,
    vl: &VlEngine,
    ctx: &Context,
    reqs: &[&FrontRequest],
    sources: &[Source],
) -> Result<Front<'a>> {
    let mut vae_dispatches = Vec::new();
    let mut dispatches = Vec::new();
    let mut hidden: Vec<Tensor> = Vec::with_capacity(sources.len());
    let mut cond: Vec<Tensor> = Vec::new();
    for (r, s) in reqs.iter().zip(sources) {
        let (t, c) = match s {
            Source::Cached(t, c) => (t.clone(), c.clone()),
            Source::Same(j) => (hidden[*j].clone(), cond.get(*j).cloned()),
            Source::Plan(shape, slot, vae_slot) => {
                let p = &pool
                    .get(&(shape.clone(), *slot))
                    .ok_or_else(|| Error::Internal("VL plan missing from the pool".into()))?
                    .plan;
                p.upload(ctx, &vl.cfg, &r.request)?;
                dispatches.extend(p.dispatches());
                let c = match (vae_slot, vae, &r.cond) {
                    (Some(k), Some(v), Some(input)) => {
                        let e = v.plans.get(*k).ok_or_else(|| {
                            Error::Internal("VAE plan missing from the pool".into())
                        })?;
                        e.upload(ctx, &input.image)?;
                        vae_dispatches.extend(e.dispatches());
                        Some(e.cond()?)
                    }
                    _ => None,
                };
                (p.hidden()?, c)
            }
        };
        hidden.push(t);
        if let Some(c) = c {
            cond.push(c);
        }
    }
    if !cond.is_empty() && cond.len() != hidden.len() {
        return Err(Error::Internal(format!(
            "{} condition latents for {} samples",
            cond.len(),
            hidden.len()
        )));
    }
    vae_dispatches.extend(dispatches);
    Ok(Front {
        dispatches: vae_dispatches,
        hidden,
        cond,
    })
}

/// The policy call with `front` recorded first; one verdict per sample.
fn run_policy(
    engine: &Engine,
    inputs: &Inputs,
    call: &CallOptions,
    front: &Front<'_>,
) -> Result<CallResult> {
    inputs.check(engine.config())?;
    let shape = engine.shape_for(inputs, call);
    let plan = engine.plan(shape, PlanOptions::default().with_env())?;
    let mut plan = plan
        .lock()
        .map_err(|_| Error::Internal("a call panicked while holding the plan".into()))?;
    plan.run_each_front(&engine.ctx, inputs, call, Some(front))
}
