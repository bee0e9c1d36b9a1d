//! The Wan2.2 VAE decoder on the graph layer, one latent frame per chunk,
//! in the order and names of [`super::decoder_ref`] (its module docs give
//! the math, diffusers' chunking and `feat_cache` included):
//!
//! ```text
//! latent frame [1, z, h, w] ─post_quant_conv─> conv_in ─> mid.res0 ─> mid.attention ─> mid.res1
//!   ─> up_blocks ─> norm_out + SiLU ─> conv_out ─> unpatchify + clamp ─> frames [T', 3, H, W]
//! ```
//!
//! Activations are frame-major NCHW f32 `[T, C, H, W]`, `T` the frames of
//! the level in this chunk. One graph holds two sections laid out as two
//! dispatch lists: [`FIRST`] (chunk 0, diffusers' `first_chunk`: one frame
//! at every level, 1 output frame) and [`LATER`] (every further chunk: the
//! temporal up blocks double the frames, 4 output frames for Wan2.2). Both
//! share the causal caches, [`Caches`], one `[2, C, H, W]` cache buffer per
//! cached convolution in diffusers' visiting order (`feat_idx`), which the
//! engine zeroes before chunk 0.
//!
//! **Causal 3x3x3 convolution** ([`Rec::cached_conv`]): the conv's input is
//! written into the last `T` frames of a history buffer `[2 + T, C, H, W]`
//! ([`Hist`]); its first 2 frames are copied in from the cache, output frame
//! `t` is `b + sum_k W[:, :, k] * h[t + k]`, three [`Conv2d`] launches with
//! `.tap(k)` over the frame-shifted views `h[k .. k + T]` accumulated into
//! y, and the last 2 history frames are copied back to the cache. The
//! zeroed caches give the first chunk's zero history; on the first chunk a
//! tap whose frames all lie in that zero history (`k + T <= 2`) adds
//! exactly nothing and is not launched (docs/DECISIONS.md).
//!
//! **Temporal upsampling** (`upsample3d`): on the first chunk the slot is
//! taken (diffusers marks it `Rep`) and nothing runs; on later chunks the
//! `(3, 1, 1)` `time_conv` (C -> 2C) is a cached causal conv like the others
//! (its cache is still zero on chunk 1, which is the `Rep` rule), and its
//! output `[T, 2C, H, W]` *is* the interleaved `[2T, C, H, W]` (frame `2t +
//! j` = channels `jC .. (j + 1)C` of frame t) without a move. Then nearest
//! 2x and the 3x3 `resample.1` accumulate onto the block's DupUp3D shortcut
//! (first chunk: its first `ft - 1` frames dropped, [`Shuffle::dup_up`]).

use ewam_kernels::conv2d::Geometry;
use ewam_kernels::shuffle::Shuffle;
use ewam_kernels::{Dtype, Error, Result};

use super::config::WanVaeConfig;
use super::weights::{Attention, Conv, DecoderWeights, ResBlock, Resample as Upsampler, UpBlock};
use crate::graph::ops::Axpby;
use crate::graph::ops_conv::{ChannelNorm, Conv2d, Resample};
use crate::graph::ops_vae::WideAttention;
use crate::graph::{Graph, Val};

/// The section (and dispatch list) of chunk 0.
pub const FIRST: &str = "first";
/// The section (and dispatch list) of every later chunk.
pub const LATER: &str = "later";

/// Frames of causal history a cache holds (the 3x3x3 kernels' `kt - 1`).
pub const CACHE_T: usize = 2;

/// The buffers a caller writes or reads.
#[derive(Debug, Clone)]
pub struct DecBufs {
    /// The chunk's latent frame `[1, z, h, w]`, denormalised (persistent,
    /// read by both sections).
    pub latent: Val,
    /// Chunk 0's frames `[1, 3, H, W]` in [-1, 1].
    pub first: Val,
    /// A later chunk's frames `[ft, 3, H, W]` in [-1, 1].
    pub later: Val,
    /// Every causal cache: zero them before chunk 0.
    pub caches: Vec<Val>,
    /// With `trace`: persistent copies of chunk 0's intermediates, named
    /// like the fixtures' keys (`dec1.post_quant`, `dec1.conv_in`,
    /// `dec1.mid`, `dec1.up.{i}`, `dec1.out`).
    pub trace: Vec<(String, Val)>,
}

/// `[T, C, H, W]` of a frame-major value (zeros for other ranks, which the
/// launchers reject by name).
fn dims(v: &Val) -> [usize; 4] {
    match *v.shape.as_slice() {
        [t, c, h, w] => [t, c, h, w],
        _ => [0; 4],
    }
}

fn temp(g: &mut Graph, name: &str, d: [usize; 4]) -> Val {
    g.temp(name, &d, Dtype::F32)
}

/// `y = x` ([`Axpby::copy`]).
fn copy(g: &mut Graph, label: &str, x: &Val, y: &Val) {
    g.op(Axpby::copy(label, x, y));
}

/// The causal caches (diffusers' `feat_cache`): one `[2, C, H, W]` buffer
/// per cached convolution, handed out in visiting order each chunk.
#[derive(Debug, Default)]
pub struct Caches {
    vals: Vec<Val>,
    idx: usize,
}

impl Caches {
    /// `feat_idx = [0]`.
    fn start_chunk(&mut self) {
        self.idx = 0;
    }

    /// The next slot (declared on first use), `[2, c, h, w]`.
    fn slot(&mut self, g: &mut Graph, name: &str, [c, h, w]: [usize; 3]) -> Result<Val> {
        let shape = [CACHE_T, c, h, w];
        if self.idx == self.vals.len() {
            self.vals.push(g.cache(name, &shape, Dtype::F32));
        }
        let v = self.vals[self.idx].clone();
        self.idx += 1;
        if v.shape != shape {
            return Err(Error::shape(
                "wan vae decoder",
                format!("{name} (cache slot {})", self.idx - 1),
                format!("{shape:?} in every chunk"),
                &v.shape,
            ));
        }
        Ok(v)
    }
}

/// A causal conv's input history `[2 + T, C, H, W]`: frames 0, 1 from the
/// cache, then the T input frames (written by the op before the conv).
struct Hist {
    buf: Val,
    t: usize,
    frame: usize,
}

impl Hist {
    fn new(g: &mut Graph, name: &str, [t, c, h, w]: [usize; 4]) -> Hist {
        let buf = g.temp(
            &format!("{name}.history"),
            &[CACHE_T + t, c, h, w],
            Dtype::F32,
        );
        Hist {
            buf,
            t,
            frame: c * h * w,
        }
    }
    /// `n` frames from frame `start`.
    fn frames(&self, start: usize, n: usize) -> Result<Val> {
        let [_, c, h, w] = dims(&self.buf);
        self.buf.slice(start * self.frame, &[n, c, h, w])
    }
    /// The input frames (after the cached ones).
    fn x(&self) -> Result<Val> {
        self.frames(CACHE_T, self.t)
    }
}

/// One chunk's recording: the graph, the shared caches, which chunk.
struct Rec<'a> {
    g: &'a mut Graph,
    caches: &'a mut Caches,
    first: bool,
    trace: Option<&'a mut Vec<(String, Val)>>,
}

impl Rec<'_> {
    /// With a trace (chunk 0 only): copy `v` into a persistent buffer.
    fn keep(&mut self, name: &str, v: &Val) {
        if let Some(kept) = self.trace.as_deref_mut() {
            let y = self.g.persistent(name, &v.shape, Dtype::F32);
            copy(self.g, name, v, &y);
            kept.push((name.into(), y));
        }
    }

    /// `y (=|+=) b + sum_k W[:, :, k] * h[k .. k + T]` over the history
    /// `cache ++ x` of a causal `[O, I, 3, kh, kw]` weight; the cache
    /// updated to the last two history frames (module docs).
    fn cached_conv(
        &mut self,
        label: &str,
        h: &Hist,
        c: &Conv<Val>,
        geom: Geometry,
        y: &Val,
        accumulate: bool,
    ) -> Result<()> {
        let [t, ci, hh, ww] = dims(&h.x()?);
        let kt = c.weight.shape.get(2).copied().unwrap_or(0);
        if c.weight.shape.len() != 5 || kt != CACHE_T + 1 {
            return Err(Error::shape(
                label,
                "weight",
                "[O, I, 3, kh, kw] (a causal 3-tap conv)",
                &c.weight.shape,
            ));
        }
        let cache = self
            .caches
            .slot(self.g, &format!("{label}.cache"), [ci, hh, ww])?;
        copy(
            self.g,
            &format!("{label}.cache_in"),
            &cache,
            &h.frames(0, CACHE_T)?,
        );
        let taps: Vec<usize> = (0..kt)
            .filter(|&k| !(self.first && k + t <= CACHE_T))
            .collect();
        for (n, &k) in taps.iter().enumerate() {
            let l = format!("{label}.tap{k}");
            let op = Conv2d::new(&l, &h.frames(k, t)?, &c.weight, y, geom).tap(k);
            let op = if n == 0 { op.bias(&c.bias) } else { op };
            self.g.op(if n > 0 || accumulate {
                op.residual()
            } else {
                op
            });
        }
        copy(
            self.g,
            &format!("{label}.cache_out"),
            &h.frames(t, CACHE_T)?,
            &cache,
        );
        Ok(())
    }

    /// `y = silu(norm(x))` into a new history buffer (a cached conv's input).
    fn norm_silu(&mut self, label: &str, x: &Val, gamma: &Val) -> Result<Hist> {
        let h = Hist::new(self.g, label, dims(x));
        self.g.op(ChannelNorm::new(label, x, gamma, &h.x()?).silu());
        Ok(h)
    }

    /// `WanResidualBlock` into `out` `[T, Cout, H, W]`:
    /// `out = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))`.
    fn res_block(&mut self, p: &str, x: &Val, r: &ResBlock<Val>, out: &Val) -> Result<()> {
        match &r.shortcut {
            Some(s) => {
                let l = format!("{p}.conv_shortcut");
                let op = Conv2d::new(&l, x, &s.weight, out, Geometry::Pointwise);
                self.g.op(op.bias(&s.bias));
            }
            None => copy(self.g, &format!("{p}.shortcut"), x, out),
        }
        let [t, _, h, w] = dims(x);
        let cout = dims(out)[1];
        let n1 = self.norm_silu(&format!("{p}.norm1"), x, &r.norm1)?;
        let c1 = temp(self.g, &format!("{p}.conv1"), [t, cout, h, w]);
        self.cached_conv(
            &format!("{p}.conv1"),
            &n1,
            &r.conv1,
            Geometry::Same3x3,
            &c1,
            false,
        )?;
        let n2 = self.norm_silu(&format!("{p}.norm2"), &c1, &r.norm2)?;
        self.cached_conv(
            &format!("{p}.conv2"),
            &n2,
            &r.conv2,
            Geometry::Same3x3,
            out,
            true,
        )
    }

    /// `WanAttentionBlock` into `out`: `out = x + proj(attn(to_qkv(norm(x))))`,
    /// per frame, one head of width C over the pixels ([`WideAttention`]).
    fn attention(&mut self, p: &str, x: &Val, a: &Attention<Val>, out: &Val) -> Result<()> {
        let [t, c, h, w] = dims(x);
        let n = temp(self.g, &format!("{p}.norm"), [t, c, h, w]);
        self.g
            .op(ChannelNorm::new(&format!("{p}.norm"), x, &a.norm, &n));
        let qkv = temp(self.g, &format!("{p}.to_qkv"), [t, 3 * c, h, w]);
        let l = format!("{p}.to_qkv");
        let op = Conv2d::new(&l, &n, &a.to_qkv.weight, &qkv, Geometry::Pointwise);
        self.g.op(op.bias(&a.to_qkv.bias));
        let o = temp(self.g, &format!("{p}.attn"), [t, c, h, w]);
        self.g.op(WideAttention::new(p, &qkv, &o));
        copy(self.g, &format!("{p}.shortcut"), x, out);
        let l = format!("{p}.proj");
        let op = Conv2d::new(&l, &o, &a.proj.weight, out, Geometry::Pointwise);
        self.g.op(op.bias(&a.proj.bias).residual());
        Ok(())
    }

    /// `upsample3d`'s temporal doubling: the slot only on the first chunk
    /// (`Rep`), else the cached `time_conv` whose `[T, 2C, H, W]` output is
    /// the interleaved `[2T, C, H, W]`.
    fn time_upsample(&mut self, label: &str, x: &Val, tc: &Conv<Val>) -> Result<Val> {
        let [t, c, h, w] = dims(x);
        if self.first {
            self.caches
                .slot(self.g, &format!("{label}.cache"), [c, h, w])?;
            return Ok(x.clone());
        }
        let hist = Hist::new(self.g, label, [t, c, h, w]);
        copy(self.g, &format!("{label}.input"), x, &hist.x()?);
        let y = temp(self.g, label, [t, 2 * c, h, w]);
        self.cached_conv(label, &hist, tc, Geometry::Pointwise, &y, false)?;
        y.reshape(&[2 * t, c, h, w])
    }

    /// `WanResample` (`upsample2d` / `upsample3d`) of `x`, accumulated onto
    /// `out` (which holds the block's DupUp3D shortcut).
    fn upsample(&mut self, p: &str, x: &Val, u: &Upsampler<Val>, out: &Val) -> Result<()> {
        let x = match &u.time_conv {
            Some(tc) => self.time_upsample(&format!("{p}.time_conv"), x, tc)?,
            None => x.clone(),
        };
        let [t, c, h, w] = dims(&x);
        let up = temp(self.g, &format!("{p}.upsample"), [t, c, 2 * h, 2 * w]);
        let l = format!("{p}.upsample");
        self.g.op(Resample::new(&l, &x, &up, Shuffle::Upsample2x));
        let l = format!("{p}.resample.1");
        let op = Conv2d::new(&l, &up, &u.conv.weight, out, Geometry::Same3x3);
        self.g.op(op.bias(&u.conv.bias).residual());
        Ok(())
    }

    /// One `WanResidualUpBlock` (level `i`): the residual blocks, then (all
    /// but the last level) the upsampler onto the DupUp3D shortcut of x.
    fn up_block(&mut self, cfg: &WanVaeConfig, i: usize, x: &Val, b: &UpBlock<Val>) -> Result<Val> {
        let p = format!("vae.decoder.up_blocks.{i}");
        let [t, cin, h, w] = dims(x);
        let cout = cfg.decoder_dims()[i + 1];
        let mut cur = x.clone();
        for (j, r) in b.resnets.iter().enumerate() {
            let out = temp(self.g, &format!("{p}.resnets.{j}"), [t, cout, h, w]);
            self.res_block(&format!("{p}.resnets.{j}"), &cur, r, &out)?;
            cur = out;
        }
        let Some(u) = &b.upsampler else {
            return Ok(cur);
        };
        let ft = if u.time_conv.is_some() { 2 } else { 1 };
        let op = Shuffle::dup_up(cin, cout, ft, self.first);
        let d = op
            .out_dims(t, cin, h, w)
            .map_err(|m| Error::arg(&p, "avg_shortcut", format!("DupUp3D {cin} -> {cout}: {m}")))?;
        let s = temp(self.g, &format!("{p}.avg_shortcut"), d);
        self.g
            .op(Resample::new(&format!("{p}.avg_shortcut"), x, &s, op));
        self.upsample(&format!("{p}.upsampler"), &cur, u, &s)?;
        Ok(s)
    }

    /// `WanDecoder3d.forward` on one chunk after `post_quant_conv`: frames
    /// `[T', 3, 2H', 2W']` in [-1, 1] into a new persistent `name`.
    fn chunk(
        &mut self,
        cfg: &WanVaeConfig,
        wt: &DecoderWeights<Val>,
        latent: &Val,
        name: &str,
    ) -> Result<Val> {
        self.caches.start_chunk();
        let [t, z, h, w] = dims(latent);
        let pq = Hist::new(self.g, "vae.decoder.conv_in", [t, z, h, w]);
        let pqc = &wt.post_quant_conv;
        let op = Conv2d::new(
            "vae.post_quant_conv",
            latent,
            &pqc.weight,
            &pq.x()?,
            Geometry::Pointwise,
        );
        self.g.op(op.bias(&pqc.bias));
        self.keep("dec1.post_quant", &pq.x()?);
        let d0 = cfg.decoder_dims()[0];
        let x = temp(self.g, "vae.decoder.conv_in", [t, d0, h, w]);
        self.cached_conv(
            "vae.decoder.conv_in",
            &pq,
            &wt.conv_in,
            Geometry::Same3x3,
            &x,
            false,
        )?;
        self.keep("dec1.conv_in", &x);
        let m = "vae.decoder.mid_block";
        let r0 = temp(self.g, &format!("{m}.resnets.0"), dims(&x));
        self.res_block(&format!("{m}.resnets.0"), &x, &wt.mid.res0, &r0)?;
        let a = temp(self.g, &format!("{m}.attentions.0"), dims(&x));
        self.attention(&format!("{m}.attentions.0"), &r0, &wt.mid.attn, &a)?;
        let mut x = temp(self.g, &format!("{m}.resnets.1"), dims(&x));
        self.res_block(&format!("{m}.resnets.1"), &a, &wt.mid.res1, &x)?;
        self.keep("dec1.mid", &x);
        for (i, b) in wt.up_blocks.iter().enumerate() {
            x = self.up_block(cfg, i, &x, b)?;
            self.keep(&format!("dec1.up.{i}"), &x);
        }
        let [t, _, h, w] = dims(&x);
        let n = self.norm_silu("vae.decoder.norm_out", &x, &wt.norm_out)?;
        let co = temp(self.g, "vae.decoder.conv_out", [t, cfg.out_channels, h, w]);
        self.cached_conv(
            "vae.decoder.conv_out",
            &n,
            &wt.conv_out,
            Geometry::Same3x3,
            &co,
            false,
        )?;
        self.keep("dec1.out", &co);
        let op = Shuffle::unpatchify();
        let d = op
            .out_dims(t, cfg.out_channels, h, w)
            .map_err(|m| Error::arg("vae.unpatchify", "conv_out", m))?;
        let frames = self.g.persistent(name, &d, Dtype::F32);
        self.g
            .op(Resample::new("vae.unpatchify", &co, &frames, op).clamp(-1.0, 1.0));
        Ok(frames)
    }
}

/// Record the decoder for `lh x lw` latent frames: section [`FIRST`] (chunk
/// 0) and section [`LATER`] (any later chunk), sharing the latent input and
/// the caches; with `trace`, chunk 0's intermediates ([`DecBufs::trace`]).
pub fn record(
    g: &mut Graph,
    cfg: &WanVaeConfig,
    wt: &DecoderWeights<Val>,
    lh: usize,
    lw: usize,
    trace: bool,
) -> Result<DecBufs> {
    if cfg.patch_size != 2 || cfg.out_channels != 12 {
        return Err(Error::arg(
            "wan vae decoder",
            "patch_size / out_channels",
            format!(
                "{} / {}: the unpatchify is 2x2 of 3-channel frames (2 / 12)",
                cfg.patch_size, cfg.out_channels
            ),
        ));
    }
    let latent = g.persistent("vae.latent", &[1, cfg.z_dim, lh, lw], Dtype::F32);
    let mut caches = Caches::default();
    let mut kept = Vec::new();
    g.section(FIRST);
    let mut rec = Rec {
        g,
        caches: &mut caches,
        first: true,
        trace: trace.then_some(&mut kept),
    };
    let first = rec.chunk(cfg, wt, &latent, "vae.frames.first")?;
    rec.g.section(LATER);
    (rec.first, rec.trace) = (false, None);
    let later = rec.chunk(cfg, wt, &latent, "vae.frames.later")?;
    Ok(DecBufs {
        latent,
        first,
        later,
        caches: caches.vals,
        trace: kept,
    })
}
