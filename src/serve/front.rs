//! The GPU worker's VL front end (`ewam serve --vl DIR`): Qwen3-VL's
//! dispatches for a batch of pixel observations, recorded in front of the
//! policy call in the same command buffer ([`Front`]), and a cache of hidden
//! states for repeated observations.
//!
//! **Plans.** A [`VlPlan`] is specialised to a [`VlShape`] (prompt tokens,
//! image grids) and owns its tables and activations, so two samples of one
//! batch need two plan instances even when their shapes agree: the pool
//! keeps one plan per `(shape, slot)`, slot `k` serving the `k`-th sample of
//! that shape in a batch. Plans are built on first use ([`VlEngine::build_plan`])
//! and the least recently used are dropped beyond `max(POOL_PLANS, max_batch)`.
//!
//! **Cache.** The VL result depends only on the instruction and the image
//! bytes ([`CacheKey`], compared byte for byte, never by a hash alone). A
//! sample whose key is cached contributes no dispatches, only its cached
//! `[L, N, D]` tensor to [`Front::hidden`]; two samples of one batch with the
//! same key share one computation. After the call every computed sample
//! whose outputs were finite is copied on the device (`copy_buffer_to_buffer`,
//! its own submission right after the call, before anything rewrites the
//! plan) into a buffer of its own. The cache holds at most `entries` results
//! and `bytes` bytes (device hidden states plus the host copies of the keys);
//! the least recently used go first; `entries = 0` disables it. A cached
//! answer is the computed one bit for bit: the policy reads the same values.

use std::collections::HashMap;
use std::sync::Arc;

use ewam_kernels::{Dtype, Error, Result, Tensor};

use super::pixels::{CacheKey, FrontRequest};
use crate::call::{CallOptions, Outputs};
use crate::context::Context;
use crate::io::Inputs;
use crate::models::ewam::{CallTiming, Engine, Front, PlanOptions};
use crate::models::qwen3vl::engine::{VlEngine, VlPlan};
use crate::models::qwen3vl::forward::VlShape;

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

    /// The cached hidden states of `key`, marked used at `tick`.
    fn get(&mut self, key: &CacheKey, tick: u64) -> Option<Tensor> {
        let e = self.entries.get_mut(key)?;
        e.used = tick;
        Some(e.hidden.clone())
    }

    /// Copy `src` (`[L, N, D]` f32) into a new buffer kept under `key`,
    /// dropping the least recently used entries to stay within the bounds.
    fn insert(
        &mut self,
        ctx: &Context,
        key: &Arc<CacheKey>,
        src: &Tensor,
        tick: u64,
    ) -> Result<()> {
        let bytes = src.byte_size() + key.bytes() as u64;
        if self.max_entries == 0 || bytes > self.max_bytes || self.entries.contains_key(key) {
            return Ok(());
        }
        while !self.entries.is_empty()
            && (self.entries.len() >= self.max_entries || self.bytes + bytes > self.max_bytes)
        {
            self.evict_oldest();
        }
        let hidden = ctx.empty("vl cache", &src.shape, Dtype::F32)?;
        let mut enc = ctx.encoder("vl cache copy");
        enc.copy_buffer_to_buffer(&src.buffer, src.offset, &hidden.buffer, 0, src.byte_size());
        ctx.submit_wait("vl cache copy", enc)?;
        self.bytes += bytes;
        let entry = Cached {
            hidden,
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

/// Where one sample of a batch gets its hidden states.
#[derive(Clone)]
enum Source {
    Cached(Tensor),
    /// Computed by the pool's plan `(shape, slot)`.
    Plan(VlShape, usize),
    /// The same key as an earlier sample of the batch: its result.
    Same(usize),
}

/// Per call: VL samples computed and taken from the cache.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrontCounts {
    pub computed: usize,
    pub cached: usize,
}

/// The worker's front end: the model, its plan pool and the cache.
pub struct FrontEnd {
    pub vl: Arc<VlEngine>,
    pool: HashMap<(VlShape, usize), Pooled>,
    max_pool: usize,
    pub cache: HiddenCache,
    tick: u64,
}

impl FrontEnd {
    pub fn new(vl: Arc<VlEngine>, max_batch: usize, cache: HiddenCache) -> FrontEnd {
        FrontEnd {
            vl,
            pool: HashMap::new(),
            max_pool: POOL_PLANS.max(max_batch),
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
            let front = front_of(&self.pool, &self.vl, ctx, reqs, &sources)?;
            let result = run_policy(engine, inputs, call, &front)?;
            let fresh: Vec<(usize, Tensor)> = sources
                .iter()
                .enumerate()
                .filter(|(i, s)| matches!(s, Source::Plan(..)) && result.2[*i].is_ok())
                .map(|(i, _)| (i, front.hidden[i].clone()))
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
                .filter(|s| matches!(s, Source::Cached(_)))
                .count(),
        };
        for (i, t) in fresh {
            // A failed copy costs only the cache entry.
            if let Err(e) = self.cache.insert(ctx, &reqs[i].key, &t, self.tick) {
                eprintln!("ewam serve: caching VL hidden states: {e}");
            }
        }
        self.trim_pool();
        Ok((result, counts))
    }

    /// Each sample's source; the plans the computed ones need are built.
    fn assign(&mut self, ctx: &Context, reqs: &[&FrontRequest]) -> Result<Vec<Source>> {
        let mut sources = Vec::with_capacity(reqs.len());
        let mut slots: HashMap<&VlShape, usize> = HashMap::new();
        for (i, r) in reqs.iter().enumerate() {
            if let Some(j) = reqs[..i].iter().position(|p| p.key == r.key) {
                sources.push(Source::Same(j));
                continue;
            }
            if let Some(t) = self.cache.get(&r.key, self.tick) {
                sources.push(Source::Cached(t));
                continue;
            }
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
            sources.push(Source::Plan(k.0, k.1));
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

/// Upload the computed samples' tables and collect the front end of the
/// call: their dispatches, and every sample's hidden states.
fn front_of<'a>(
    pool: &'a HashMap<(VlShape, usize), Pooled>,
    vl: &VlEngine,
    ctx: &Context,
    reqs: &[&FrontRequest],
    sources: &[Source],
) -> Result<Front<'a>> {
    let mut dispatches = Vec::new();
    let mut hidden: Vec<Tensor> = Vec::with_capacity(sources.len());
    for (r, s) in reqs.iter().zip(sources) {
        let t = match s {
            Source::Cached(t) => t.clone(),
            Source::Same(j) => hidden[*j].clone(),
            Source::Plan(shape, slot) => {
                let p = &pool
                    .get(&(shape.clone(), *slot))
                    .ok_or_else(|| Error::Internal("VL plan missing from the pool".into()))?
                    .plan;
                p.upload(ctx, &vl.cfg, &r.request)?;
                dispatches.extend(p.dispatches());
                p.hidden()?
            }
        };
        hidden.push(t);
    }
    Ok(Front {
        dispatches,
        hidden,
        cond: Vec::new(),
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
