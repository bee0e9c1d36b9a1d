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
use super::forward::{attention, conv_op, copy, dims, shortcut, temp, Trace};
use super::weights::{Conv, DecoderWeights, ResBlock, Resample as Upsampler, UpBlock};
use crate::graph::ops_conv::{ChannelNorm, Conv2d, Resample};
use crate::graph::{Graph, Val, HERE};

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

    /// The next slot `[2, c, h, w]`, declared on first use as `name` in the
    /// current scope.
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
                format!("{} (cache slot {})", g.name(name), self.idx - 1),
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
    /// The history of a `[t, c, h, w]` input, named `history` in the scope
    /// of what it holds.
    fn new(g: &mut Graph, [t, c, h, w]: [usize; 4]) -> Hist {
        Hist {
            buf: temp(g, "history", [CACHE_T + t, c, h, w]),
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

/// `y = silu(norm(x))` into a new history buffer (a cached conv's input).
fn norm_silu(g: &mut Graph, name: &str, x: &Val, gamma: &Val) -> Result<Hist> {
    let h = g.scope(name, |g| Ok(Hist::new(g, dims(x))))?;
    g.op(ChannelNorm::new(name, x, gamma, &h.x()?).silu());
    Ok(h)
}

/// What one chunk's recording reads: the model, and which chunk.
struct Dec<'a> {
    cfg: &'a WanVaeConfig,
    w: &'a DecoderWeights<Val>,
    first: bool,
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
    let mut caches = Caches::default();
    let mut tr = Trace::new(trace);
    let (latent, first, later) = g.scope("vae", |g| {
        let latent = g.persistent("latent", &[1, cfg.z_dim, lh, lw], Dtype::F32);
        g.section(FIRST);
        let dec = Dec {
            cfg,
            w: wt,
            first: true,
        };
        let first = dec.chunk(g, &mut caches, &mut tr, &latent, "frames.first")?;
        g.section(LATER);
        let dec = Dec {
            first: false,
            ..dec
        };
        let mut untraced = Trace::new(false);
        let later = dec.chunk(g, &mut caches, &mut untraced, &latent, "frames.later")?;
        Ok((latent, first, later))
    })?;
    Ok(DecBufs {
        latent,
        first,
        later,
        caches: caches.vals,
        trace: tr.kept,
    })
}

impl Dec<'_> {
    /// One chunk of `AutoencoderKLWan.decode`: `post_quant_conv`, the
    /// decoder, the unpatchify clamped to [-1, 1] into a new persistent
    /// `name`.
    fn chunk(
        &self,
        g: &mut Graph,
        c: &mut Caches,
        tr: &mut Trace,
        latent: &Val,
        name: &str,
    ) -> Result<Val> {
        c.start_chunk();
        let pq = g.scope("decoder.conv_in", |g| Ok(Hist::new(g, dims(latent))))?;
        let pqc = &self.w.post_quant_conv;
        g.op(conv_op(
            "post_quant_conv",
            latent,
            pqc,
            &pq.x()?,
            Geometry::Pointwise,
        ));
        tr.keep(g, "dec1.post_quant", &pq.x()?);
        let co = g.scope("decoder", |g| self.decoder(g, c, tr, &pq))?;
        let [t, ch, h, w] = dims(&co);
        let op = Shuffle::unpatchify();
        let d = op
            .out_dims(t, ch, h, w)
            .map_err(|m| Error::arg(g.name("unpatchify"), "conv_out", m))?;
        let frames = g.persistent(name, &d, Dtype::F32);
        g.op(Resample::new("unpatchify", &co, &frames, op).clamp(-1.0, 1.0));
        Ok(frames)
    }

    /// `WanDecoder3d.forward` on one chunk after `post_quant_conv` (`pq`
    /// the history of `conv_in`'s input): conv_out's frames `[T', 12, H, W]`.
    fn decoder(&self, g: &mut Graph, c: &mut Caches, tr: &mut Trace, pq: &Hist) -> Result<Val> {
        let (cfg, wt) = (self.cfg, self.w);
        let [t, _, h, w] = dims(&pq.x()?);
        let x = temp(g, "conv_in", [t, cfg.decoder_dims()[0], h, w]);
        let geom = Geometry::Same3x3;
        g.scope("conv_in", |g| {
            self.cached_conv(g, c, pq, &wt.conv_in, geom, &x, false)
        })?;
        tr.keep(g, "dec1.conv_in", &x);
        let m = &wt.mid;
        let ch = dims(&x)[1];
        let mut x = g.scope("mid_block", |g| {
            let r0 = g.scope(("resnets", 0), |g| self.res_block(g, c, &x, &m.res0, ch))?;
            let a = g.scope(("attentions", 0), |g| attention(g, &r0, &m.attn))?;
            g.scope(("resnets", 1), |g| self.res_block(g, c, &a, &m.res1, ch))
        })?;
        tr.keep(g, "dec1.mid", &x);
        for (i, b) in wt.up_blocks.iter().enumerate() {
            x = g.scope(("up_blocks", i), |g| self.up_block(g, c, i, &x, b))?;
            tr.keep(g, &format!("dec1.up.{i}"), &x);
        }
        let [t, _, h, w] = dims(&x);
        let n = norm_silu(g, "norm_out", &x, &wt.norm_out)?;
        let co = temp(g, "conv_out", [t, cfg.out_channels, h, w]);
        g.scope("conv_out", |g| {
            self.cached_conv(g, c, &n, &wt.conv_out, geom, &co, false)
        })?;
        tr.keep(g, "dec1.out", &co);
        Ok(co)
    }

    /// `y (=|+=) b + sum_k W[:, :, k] * h[k .. k + T]` over the history
    /// `cache ++ x` of a causal `[O, I, 3, kh, kw]` weight; the cache
    /// updated to the last two history frames (module docs). Launches
    /// `cache_in`, `tap{k}` and `cache_out` in the conv's scope.
    #[allow(clippy::too_many_arguments)]
    fn cached_conv(
        &self,
        g: &mut Graph,
        caches: &mut Caches,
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
                g.name(HERE),
                "weight",
                "[O, I, 3, kh, kw] (a causal 3-tap conv)",
                &c.weight.shape,
            ));
        }
        let cache = caches.slot(g, "cache", [ci, hh, ww])?;
        copy(g, "cache_in", &cache, &h.frames(0, CACHE_T)?);
        let taps: Vec<usize> = (0..kt)
            .filter(|&k| !(self.first && k + t <= CACHE_T))
            .collect();
        for (n, &k) in taps.iter().enumerate() {
            let op = Conv2d::new(&format!("tap{k}"), &h.frames(k, t)?, &c.weight, y, geom).tap(k);
            let op = if n == 0 { op.bias(&c.bias) } else { op };
            g.op(if n > 0 || accumulate {
                op.residual()
            } else {
                op
            });
        }
        copy(g, "cache_out", &h.frames(t, CACHE_T)?, &cache);
        Ok(())
    }

    /// `WanResidualBlock` into a new temporary `[T, cout, H, W]` named by
    /// the scope: `out = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))`.
    fn res_block(
        &self,
        g: &mut Graph,
        c: &mut Caches,
        x: &Val,
        r: &ResBlock<Val>,
        cout: usize,
    ) -> Result<Val> {
        let [t, _, h, w] = dims(x);
        let out = temp(g, HERE, [t, cout, h, w]);
        shortcut(g, x, r, &out);
        let geom = Geometry::Same3x3;
        let n1 = norm_silu(g, "norm1", x, &r.norm1)?;
        let c1 = temp(g, "conv1", [t, cout, h, w]);
        g.scope("conv1", |g| {
            self.cached_conv(g, c, &n1, &r.conv1, geom, &c1, false)
        })?;
        let n2 = norm_silu(g, "norm2", &c1, &r.norm2)?;
        g.scope("conv2", |g| {
            self.cached_conv(g, c, &n2, &r.conv2, geom, &out, true)
        })?;
        Ok(out)
    }

    /// `upsample3d`'s temporal doubling (in the scope of `time_conv`): the
    /// slot only on the first chunk (`Rep`), else the cached `time_conv`
    /// whose `[T, 2C, H, W]` output is the interleaved `[2T, C, H, W]`.
    fn time_upsample(&self, g: &mut Graph, c: &mut Caches, x: &Val, tc: &Conv<Val>) -> Result<Val> {
        let [t, ch, h, w] = dims(x);
        if self.first {
            c.slot(g, "cache", [ch, h, w])?;
            return Ok(x.clone());
        }
        let hist = Hist::new(g, [t, ch, h, w]);
        copy(g, "input", x, &hist.x()?);
        let y = temp(g, HERE, [t, 2 * ch, h, w]);
        self.cached_conv(g, c, &hist, tc, Geometry::Pointwise, &y, false)?;
        y.reshape(&[2 * t, ch, h, w])
    }

    /// `WanResample` (`upsample2d` / `upsample3d`) of `x`, accumulated onto
    /// `out` (which holds the block's DupUp3D shortcut).
    fn upsample(
        &self,
        g: &mut Graph,
        c: &mut Caches,
        x: &Val,
        u: &Upsampler<Val>,
        out: &Val,
    ) -> Result<()> {
        let x = match &u.time_conv {
            Some(tc) => g.scope("time_conv", |g| self.time_upsample(g, c, x, tc))?,
            None => x.clone(),
        };
        let [t, ch, h, w] = dims(&x);
        let up = temp(g, "upsample", [t, ch, 2 * h, 2 * w]);
        g.op(Resample::new("upsample", &x, &up, Shuffle::Upsample2x));
        g.op(conv_op("resample.1", &up, &u.conv, out, Geometry::Same3x3).residual());
        Ok(())
    }

    /// One `WanResidualUpBlock` (level `i`): the residual blocks, then (all
    /// but the last level) the upsampler onto the DupUp3D shortcut of x.
    fn up_block(
        &self,
        g: &mut Graph,
        c: &mut Caches,
        i: usize,
        x: &Val,
        b: &UpBlock<Val>,
    ) -> Result<Val> {
        let [t, cin, h, w] = dims(x);
        let cout = self.cfg.decoder_dims()[i + 1];
        let mut cur = x.clone();
        for (j, r) in b.resnets.iter().enumerate() {
            cur = g.scope(("resnets", j), |g| self.res_block(g, c, &cur, r, cout))?;
        }
        let Some(u) = &b.upsampler else {
            return Ok(cur);
        };
        let ft = if u.time_conv.is_some() { 2 } else { 1 };
        let op = Shuffle::dup_up(cin, cout, ft, self.first);
        let d = op.out_dims(t, cin, h, w).map_err(|m| {
            Error::arg(
                g.name(HERE),
                "avg_shortcut",
                format!("DupUp3D {cin} -> {cout}: {m}"),
            )
        })?;
        let s = temp(g, "avg_shortcut", d);
        g.op(Resample::new("avg_shortcut", x, &s, op));
        g.scope("upsampler", |g| self.upsample(g, c, &cur, u, &s))?;
        Ok(s)
    }
}
