//! The front end's cache of results ([`HiddenCache`]): the hidden states
//! (and condition latents) of earlier observations, on the device.
//!
//! The VL result depends only on the instruction and the image bytes
//! ([`CacheKey`], compared byte for byte, never by a hash alone), the
//! condition latent only on the camera image's bytes (part of the same key):
//! an entry holds the hidden states and, when the VAE computed it, the
//! condition latent (a sample that needs the latent and finds an entry
//! without one is a miss; its result replaces the entry). Results are copies
//! on the device (`copy_buffer_to_buffer`, their own submission right after
//! the call, before anything rewrites the plans) into buffers of their own.
//! The cache holds at most `entries` results and `bytes` bytes (device
//! tensors plus the host copies of the keys); the least recently used go
//! first; `entries = 0` disables it. A cached answer is the computed one bit
//! for bit: the policy reads the same values.

use std::collections::HashMap;
use std::sync::Arc;

use ewam_kernels::{Dtype, Result, Tensor};

use super::request::CacheKey;
use crate::context::Context;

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

    /// A cache that keeps nothing (`entries = 0`).
    pub fn disabled() -> HiddenCache {
        HiddenCache::new(0, 0)
    }

    /// The cached hidden states of `key` (and its condition latent, which
    /// must be there when `need_cond`), marked used at `tick`.
    pub(super) fn get(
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
    pub(super) fn insert(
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
