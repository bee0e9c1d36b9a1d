//! The plain CPU reference of the Wan2.2 VAE decoder (diffusers
//! `AutoencoderKLWan._decode` with `is_residual=True`): the oracle of the GPU
//! decoder, for one or several latent frames.
//!
//! Storage is f32 frames `[C, H, W]`; norms and attention dot products
//! accumulate in f64, convolutions in f32 (in a fixed order). With `d` the
//! decoder base width, `dims = d * [m_last, m_last, ..., m_0]`
//! (`dim_mult` reversed, its last entry first) and `z` the latent:
//!
//! ```text
//! z = latent * std + mean                                   (per latent channel)
//! x = post_quant_conv(z)                                    1x1x1, all frames at once
//! chunk 0 = latent frame 0 (first_chunk), chunk i = latent frame i, one cache:
//!   conv_in (causal 3x3x3)
//!   mid:   res -> attention (per frame, one head, head_dim = dims[0]) -> res
//!   up block i (in -> out):  s = x
//!          res x (num_res_blocks + 1)           (1x1x1 shortcut when in != out)
//!          if up: upsample3d (temporal, i < 2 for Wan2.2) or upsample2d
//!                 x += DupUp3D(s)               (first chunk: its first ft - 1 frames dropped)
//!   head:  silu(rms(x)) -> conv_out (causal 3x3x3, to 4 * 3 channels)
//! frames = concat over chunks; unpatchify 2x2; clamp to [-1, 1]
//! res(x)   = conv2(silu(rms2(conv1(silu(rms1(x)))))) + shortcut(x)
//! rms(x)   = x / max(|x|_C, 1e-12) * sqrt(C) * gamma       (over channels, per pixel)
//! ```
//!
//! **Causal 3x3x3 convolution with a cache.** Kernel `[O, I, 3, kh, kw]`,
//! output frame t = `sum_kt W[:, :, kt] * h[t + kt]` over the history
//! `h = zeros(2 - |cache|) ++ cache ++ x` (spatial zero padding `k/2`). After a
//! call the cache holds the last two input frames of the sequence seen so far
//! (`x[-2:]`, prefixed by the previous cache's last frame when `x` has one
//! frame), so chunking reproduces the causal convolution of the whole frame
//! sequence of its level.
//!
//! **Temporal upsampling** (`upsample3d`): on the first chunk nothing (the
//! slot is marked `Rep`); on the next a causal `time_conv` `(3,1,1)`, C -> 2C,
//! over zero history, caching `[0, x]` when x has one frame; later over the
//! cache. Output frame `2t + j` is channels `j*C .. (j+1)*C` of time_conv's
//! frame t. So `time_conv` convolves the sequence of chunks 1.. (never chunk
//! 0) causally. Then every frame gets nearest 2x and a 3x3 Conv2d.
//!
//! **DupUp3D** (`ft` temporal, `fs = 2` spatial, `r = out * ft * fs^2 / in`):
//! `y[o, t*ft + a, h*fs + p, w*fs + q] = x[(((o*ft + a)*fs + p)*fs + q) / r, t, h, w]`;
//! on the first chunk the first `ft - 1` frames are dropped.
//!
//! **Unpatchify** (patch 2): `img[c, f, 2h + ph, 2w + pw] = x[c*4 + pw*2 + ph, f, h, w]`.
//!
//! One latent frame decodes to 1 frame, every further one to
//! `prod(temporal factors)` frames (4 for Wan2.2): `1 + 4 (n - 1)`.

use super::config::WanVaeConfig;
use super::weights::{Conv, DecoderWeights, HostTensor, ResBlock, UpBlock};
use crate::{Error, Result};

/// `F.normalize`'s epsilon.
pub const NORM_EPS: f64 = 1e-12;

/// Frames `[C, H, W]` of one level, in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub frames: Vec<Vec<f32>>,
}

impl Clip {
    pub fn new(c: usize, h: usize, w: usize) -> Self {
        Clip {
            c,
            h,
            w,
            frames: Vec::new(),
        }
    }

    /// Number of frames.
    pub fn t(&self) -> usize {
        self.frames.len()
    }

    /// From `[C, T, H, W]` (one sample of diffusers' `[B, C, T, H, W]`).
    pub fn from_cthw(data: &[f32], shape: [usize; 4]) -> Result<Self> {
        let [c, t, h, w] = shape;
        if data.len() != c * t * h * w {
            return Err(Error::Shape {
                kernel: "wan_vae decoder".into(),
                argument: "latent".into(),
                expected: format!("{c}*{t}*{h}*{w} values"),
                actual: vec![data.len()],
            });
        }
        let hw = h * w;
        let frames = (0..t)
            .map(|f| {
                (0..c)
                    .flat_map(|ch| &data[(ch * t + f) * hw..(ch * t + f + 1) * hw])
                    .copied()
                    .collect()
            })
            .collect();
        Ok(Clip { c, h, w, frames })
    }

    /// To `[C, T, H, W]`.
    pub fn to_cthw(&self) -> Vec<f32> {
        let (hw, t) = (self.h * self.w, self.t());
        let mut out = vec![0f32; self.c * t * hw];
        for (f, frame) in self.frames.iter().enumerate() {
            for ch in 0..self.c {
                out[(ch * t + f) * hw..(ch * t + f + 1) * hw]
                    .copy_from_slice(&frame[ch * hw..(ch + 1) * hw]);
            }
        }
        out
    }
}

/// A view of one convolution: weight `[O, I, kt, k, k]` (a Conv2d is `kt = 1`),
/// bias `[O]`, spatial zero padding `k / 2`, stride 1.
#[derive(Debug, Clone, Copy)]
pub struct ConvView<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub out: usize,
    pub inp: usize,
    pub kt: usize,
    pub k: usize,
}

impl ConvView<'_> {
    /// Check the view's sizes against its shape.
    pub fn check(&self, name: &str) -> Result<()> {
        let n = self.out * self.inp * self.kt * self.k * self.k;
        if self.weight.len() != n || self.bias.len() != self.out || self.k % 2 == 0 {
            return Err(Error::Shape {
                kernel: "wan_vae decoder".into(),
                argument: name.into(),
                expected: format!(
                    "weight [{}, {}, {}, {}, {}] and bias [{}] (odd k)",
                    self.out, self.inp, self.kt, self.k, self.k, self.out
                ),
                actual: vec![self.weight.len(), self.bias.len()],
            });
        }
        Ok(())
    }

    /// `out[o] += sum_{i, ky, kx} W[o, i, tap, ky, kx] * x[i, y + ky - p, x + kx - p]`.
    fn accumulate(&self, out: &mut [f32], x: &[f32], tap: usize, h: usize, w: usize) {
        let (k, p, hw) = (self.k, self.k / 2, h * w);
        for o in 0..self.out {
            let orow = &mut out[o * hw..(o + 1) * hw];
            for i in 0..self.inp {
                let xi = &x[i * hw..(i + 1) * hw];
                let base = ((o * self.inp + i) * self.kt + tap) * k * k;
                for ky in 0..k {
                    for kx in 0..k {
                        let wv = self.weight[base + ky * k + kx];
                        if wv == 0.0 {
                            continue;
                        }
                        shifted_axpy(
                            orow,
                            xi,
                            wv,
                            h,
                            w,
                            ky as isize - p as isize,
                            kx as isize - p as isize,
                        );
                    }
                }
            }
        }
    }

    /// Output frames of the causal convolution of `x` after `history`
    /// (`kt - 1` frames in all, `None` = zero frame): frame t sums tap kt over
    /// `(history ++ x)[t + kt]`.
    fn causal(&self, history: &[Option<&[f32]>], x: &Clip) -> Result<Clip> {
        if x.c != self.inp || history.len() + 1 != self.kt {
            return Err(Error::Shape {
                kernel: "wan_vae decoder".into(),
                argument: "conv input".into(),
                expected: format!("{} channels, {} history frames", self.inp, self.kt - 1),
                actual: vec![x.c, history.len()],
            });
        }
        let hw = x.h * x.w;
        let seq: Vec<Option<&[f32]>> = history
            .iter()
            .copied()
            .chain(x.frames.iter().map(|f| Some(f.as_slice())))
            .collect();
        let mut out = Clip::new(self.out, x.h, x.w);
        for t in 0..x.t() {
            let mut y: Vec<f32> = (0..self.out)
                .flat_map(|o| std::iter::repeat_n(self.bias[o], hw))
                .collect();
            for tap in 0..self.kt {
                if let Some(f) = seq[t + tap] {
                    self.accumulate(&mut y, f, tap, x.h, x.w);
                }
            }
            out.frames.push(y);
        }
        Ok(out)
    }

    /// Frame by frame (a Conv2d or a 1x1x1 Conv3d: `kt = 1`).
    fn frames(&self, x: &Clip) -> Result<Clip> {
        self.causal(&[], x)
    }
}

/// `out[y, x] += a * src[y + dy, x + dx]` where the source is inside `h x w`.
fn shifted_axpy(out: &mut [f32], src: &[f32], a: f32, h: usize, w: usize, dy: isize, dx: isize) {
    let x0 = (-dx).max(0) as usize;
    let x1 = (w as isize - dx.max(0)) as usize;
    if x0 >= x1 {
        return;
    }
    for y in 0..h {
        let sy = y as isize + dy;
        if sy < 0 || sy >= h as isize {
            continue;
        }
        let s0 = (sy as usize) * w;
        let (o, s) = (
            &mut out[y * w + x0..y * w + x1],
            &src[(s0 as isize + x0 as isize + dx) as usize
                ..(s0 as isize + x1 as isize + dx) as usize],
        );
        for (ov, sv) in o.iter_mut().zip(s) {
            *ov += a * sv;
        }
    }
}

/// `x / max(|x|_C, 1e-12) * sqrt(C) * gamma[c]` per pixel, over channels.
pub fn rms_norm(x: &Clip, gamma: &[f32]) -> Result<Clip> {
    if gamma.len() != x.c {
        return Err(Error::Shape {
            kernel: "wan_vae decoder".into(),
            argument: "norm gamma".into(),
            expected: format!("[{}]", x.c),
            actual: vec![gamma.len()],
        });
    }
    let (hw, scale) = (x.h * x.w, (x.c as f64).sqrt());
    let mut out = x.clone();
    for frame in out.frames.iter_mut() {
        for p in 0..hw {
            let ss: f64 = (0..x.c).map(|c| (frame[c * hw + p] as f64).powi(2)).sum();
            let inv = scale / ss.sqrt().max(NORM_EPS);
            for (c, g) in gamma.iter().enumerate() {
                let v = &mut frame[c * hw + p];
                *v = (*v as f64 * inv * *g as f64) as f32;
            }
        }
    }
    Ok(out)
}

/// SiLU in place.
pub fn silu(x: &mut Clip) {
    for v in x.frames.iter_mut().flatten() {
        *v = ewam_kernels::gemm::silu_cpu(*v);
    }
}

/// `silu(rms(x))`.
fn norm_silu(x: &Clip, gamma: &[f32]) -> Result<Clip> {
    let mut y = rms_norm(x, gamma)?;
    silu(&mut y);
    Ok(y)
}

/// Elementwise `a += b`.
fn add(a: &mut Clip, b: &Clip) -> Result<()> {
    if (a.c, a.h, a.w, a.t()) != (b.c, b.h, b.w, b.t()) {
        return Err(Error::Shape {
            kernel: "wan_vae decoder".into(),
            argument: "residual".into(),
            expected: format!("[{}, {}, {}, {}]", a.c, a.t(), a.h, a.w),
            actual: vec![b.c, b.t(), b.h, b.w],
        });
    }
    for (x, y) in a.frames.iter_mut().flatten().zip(b.frames.iter().flatten()) {
        *x += *y;
    }
    Ok(())
}

/// One single-head spatial self-attention per frame (`WanAttentionBlock`):
/// `x + proj(softmax(q k^T / sqrt(C)) v)`, `q, k, v = to_qkv(rms(x))` (1x1,
/// rows `0..C`, `C..2C`, `2C..3C`).
pub fn attention(x: &Clip, gamma: &[f32], qkv: ConvView, proj: ConvView) -> Result<Clip> {
    let (c, hw) = (x.c, x.h * x.w);
    let q3 = qkv.frames(&rms_norm(x, gamma)?)?;
    let scale = 1.0 / (c as f64).sqrt();
    let mut att = Clip::new(c, x.h, x.w);
    for f in &q3.frames {
        // Pixel-major copies [hw, C] of q, k, v.
        let col = |part: usize, p: usize| -> Vec<f32> {
            (0..c).map(|ch| f[(part * c + ch) * hw + p]).collect()
        };
        let (q, k, v): (Vec<_>, Vec<_>, Vec<_>) = (
            (0..hw).map(|p| col(0, p)).collect(),
            (0..hw).map(|p| col(1, p)).collect(),
            (0..hw).map(|p| col(2, p)).collect(),
        );
        let mut o = vec![0f32; c * hw];
        for i in 0..hw {
            let s: Vec<f64> = k
                .iter()
                .map(|kj| crate::math::dot(&q[i], kj) * scale)
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|v| (v - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for ch in 0..c {
                let acc: f64 = e.iter().zip(&v).map(|(ej, vj)| ej * vj[ch] as f64).sum();
                o[ch * hw + i] = (acc / z) as f32;
            }
        }
        att.frames.push(o);
    }
    let mut y = proj.frames(&att)?;
    add(&mut y, x)?;
    Ok(y)
}

/// Nearest 2x spatial upsampling per frame.
pub fn upsample_nearest2(x: &Clip) -> Clip {
    let (h2, w2) = (2 * x.h, 2 * x.w);
    let mut out = Clip::new(x.c, h2, w2);
    for f in &x.frames {
        let mut y = vec![0f32; x.c * h2 * w2];
        for c in 0..x.c {
            for yy in 0..h2 {
                for xx in 0..w2 {
                    y[(c * h2 + yy) * w2 + xx] = f[(c * x.h + yy / 2) * x.w + xx / 2];
                }
            }
        }
        out.frames.push(y);
    }
    out
}

/// `DupUp3D(in, out, ft, fs = 2)` (module docs); `first_chunk` drops the
/// first `ft - 1` output frames.
pub fn dup_up(x: &Clip, out_c: usize, ft: usize, first_chunk: bool) -> Result<Clip> {
    let fs = 2;
    let total = out_c * ft * fs * fs;
    if total % x.c != 0 {
        return Err(Error::Argument {
            context: "wan_vae DupUp3D".into(),
            argument: "channels".into(),
            message: format!("{out_c} * {ft} * 4 is not a multiple of {}", x.c),
        });
    }
    let r = total / x.c;
    let (h2, w2) = (x.h * fs, x.w * fs);
    let mut out = Clip::new(out_c, h2, w2);
    for f in &x.frames {
        for a in 0..ft {
            let mut y = vec![0f32; out_c * h2 * w2];
            for o in 0..out_c {
                for yy in 0..h2 {
                    for xx in 0..w2 {
                        let k = ((o * ft + a) * fs + yy % fs) * fs + xx % fs;
                        y[(o * h2 + yy) * w2 + xx] = f[((k / r) * x.h + yy / fs) * x.w + xx / fs];
                    }
                }
            }
            out.frames.push(y);
        }
    }
    if first_chunk {
        out.frames.drain(..ft - 1);
    }
    Ok(out)
}

/// The inverse 2x2 patchify of one frame `[4C, H, W]` -> `[C, 2H, 2W]`:
/// `img[c, 2h + ph, 2w + pw] = x[c*4 + pw*2 + ph, h, w]` (diffusers `unpatchify`).
pub fn unpatchify(x: &Clip, patch: usize) -> Result<Clip> {
    let pp = patch * patch;
    if x.c % pp != 0 {
        return Err(Error::Argument {
            context: "wan_vae unpatchify".into(),
            argument: "channels".into(),
            message: format!("{} is not a multiple of {pp}", x.c),
        });
    }
    let (c, h2, w2) = (x.c / pp, x.h * patch, x.w * patch);
    let mut out = Clip::new(c, h2, w2);
    for f in &x.frames {
        let mut y = vec![0f32; c * h2 * w2];
        for ch in 0..c {
            for yy in 0..h2 {
                for xx in 0..w2 {
                    let src = ch * pp + (xx % patch) * patch + yy % patch;
                    y[(ch * h2 + yy) * w2 + xx] = f[(src * x.h + yy / patch) * x.w + xx / patch];
                }
            }
        }
        out.frames.push(y);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------
// The causal cache (diffusers' `feat_cache` / `feat_idx`)
// ---------------------------------------------------------------------------

/// One cache slot: diffusers' `None`, `"Rep"` or the cached frames.
#[derive(Debug, Clone, PartialEq)]
enum Slot {
    Empty,
    Rep,
    Frames(Vec<Vec<f32>>),
}

/// The slots of every cached convolution, visited in the same order each
/// chunk ([`FeatCache::start_chunk`] rewinds the index).
#[derive(Debug, Clone, Default)]
pub struct FeatCache {
    slots: Vec<Slot>,
    idx: usize,
}

impl FeatCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// `feat_idx = [0]`.
    pub fn start_chunk(&mut self) {
        self.idx = 0;
    }

    fn slot(&mut self) -> &mut Slot {
        if self.idx == self.slots.len() {
            self.slots.push(Slot::Empty);
        }
        self.idx += 1;
        &mut self.slots[self.idx - 1]
    }
}

/// `x[-2:]`, prefixed by `prev` when `x` has a single frame.
fn last_two(x: &Clip, prev: Option<Vec<f32>>) -> Vec<Vec<f32>> {
    let mut next = x.frames[x.t().saturating_sub(2)..].to_vec();
    if next.len() < 2 {
        if let Some(p) = prev {
            next.insert(0, p);
        }
    }
    next
}

/// Zero frames to fill the history up to `kt - 1`, then `cached`.
fn history(cached: &[Vec<f32>], kt: usize) -> Vec<Option<&[f32]>> {
    let pad = (kt - 1).saturating_sub(cached.len());
    let skip = cached.len().saturating_sub(kt - 1);
    std::iter::repeat_n(None, pad)
        .chain(cached[skip..].iter().map(|f| Some(f.as_slice())))
        .collect()
}

/// A cached causal convolution (`conv_in`, `conv1`, `conv2`, `conv_out`).
fn cached_conv(conv: ConvView, x: &Clip, cache: &mut FeatCache) -> Result<Clip> {
    let slot = cache.slot();
    let cached: &[Vec<f32>] = match slot {
        Slot::Frames(f) => f,
        _ => &[],
    };
    let next = last_two(x, cached.last().cloned());
    let y = conv.causal(&history(cached, conv.kt), x)?;
    *slot = Slot::Frames(next);
    Ok(y)
}

// ---------------------------------------------------------------------------
// Blocks
// ---------------------------------------------------------------------------

/// The weights of one `WanResidualBlock`.
#[derive(Debug, Clone, Copy)]
pub struct ResView<'a> {
    pub norm1: &'a [f32],
    pub conv1: ConvView<'a>,
    pub norm2: &'a [f32],
    pub conv2: ConvView<'a>,
    /// 1x1x1 when the channel count changes.
    pub shortcut: Option<ConvView<'a>>,
}

/// `conv2(silu(rms2(conv1(silu(rms1(x)))))) + shortcut(x)`.
pub fn res_block(b: &ResView, x: &Clip, cache: &mut FeatCache) -> Result<Clip> {
    let h = match &b.shortcut {
        Some(s) => s.frames(x)?,
        None => x.clone(),
    };
    let y = cached_conv(b.conv1, &norm_silu(x, b.norm1)?, cache)?;
    let mut y = cached_conv(b.conv2, &norm_silu(&y, b.norm2)?, cache)?;
    add(&mut y, &h)?;
    Ok(y)
}

/// `WanResample` in `upsample2d` (`time_conv: None`) or `upsample3d` mode.
#[derive(Debug, Clone, Copy)]
pub struct UpsampleView<'a> {
    /// Conv2d 3x3 after the nearest 2x, `[C, C, 1, 3, 3]`.
    pub conv: ConvView<'a>,
    /// `(3, 1, 1)` causal, `C -> 2C`.
    pub time_conv: Option<ConvView<'a>>,
}

/// The temporal doubling of `upsample3d` (module docs): nothing on the
/// first chunk, then `time_conv` with the `Rep`/frames cache and the
/// interleave of its two channel halves.
fn time_upsample(tc: ConvView, x: &Clip, cache: &mut FeatCache) -> Result<Clip> {
    let slot = cache.slot();
    let y = match slot {
        Slot::Empty => {
            *slot = Slot::Rep;
            return Ok(x.clone());
        }
        Slot::Rep => {
            let next = last_two(x, Some(vec![0f32; x.c * x.h * x.w]));
            let y = tc.causal(&history(&[], tc.kt), x)?;
            *slot = Slot::Frames(next);
            y
        }
        Slot::Frames(cached) => {
            let next = last_two(x, cached.last().cloned());
            let y = tc.causal(&history(cached, tc.kt), x)?;
            *slot = Slot::Frames(next);
            y
        }
    };
    let (c, hw) = (x.c, x.h * x.w);
    let mut out = Clip::new(c, x.h, x.w);
    for f in &y.frames {
        for j in 0..2 {
            out.frames.push(f[j * c * hw..(j + 1) * c * hw].to_vec());
        }
    }
    Ok(out)
}

/// `WanResample.forward` for the two upsampling modes.
pub fn upsample(u: &UpsampleView, x: &Clip, cache: &mut FeatCache) -> Result<Clip> {
    let x = match u.time_conv {
        Some(tc) => time_upsample(tc, x, cache)?,
        None => x.clone(),
    };
    u.conv.frames(&upsample_nearest2(&x))
}

/// One `WanResidualUpBlock`.
#[derive(Debug, Clone)]
pub struct UpView<'a> {
    pub resnets: Vec<ResView<'a>>,
    pub upsampler: Option<UpsampleView<'a>>,
    /// Output channels (DupUp3D's `out`).
    pub out: usize,
}

/// `x = res...(x); x = up(x); x += DupUp3D(input)` (no shortcut without up).
pub fn up_block(b: &UpView, x: &Clip, cache: &mut FeatCache, first_chunk: bool) -> Result<Clip> {
    let mut y = x.clone();
    for r in &b.resnets {
        y = res_block(r, &y, cache)?;
    }
    if let Some(u) = &b.upsampler {
        y = upsample(u, &y, cache)?;
        let ft = if u.time_conv.is_some() { 2 } else { 1 };
        add(&mut y, &dup_up(x, b.out, ft, first_chunk)?)?;
    }
    Ok(y)
}
// ---------------------------------------------------------------------------
// The decoder
// ---------------------------------------------------------------------------

fn shape_err(name: &str, expected: &str, actual: &[usize]) -> Error {
    Error::Shape {
        kernel: "wan_vae decoder".into(),
        argument: name.into(),
        expected: expected.into(),
        actual: actual.to_vec(),
    }
}

/// A view of a stored conv: `[O, I, kt, k, k]` or (2D) `[O, I, k, k]`.
fn conv_view<'a>(c: &'a Conv<HostTensor>, name: &str) -> Result<ConvView<'a>> {
    let s = &c.weight.shape;
    let (kt, kh, kw) = match s.len() {
        5 => (s[2], s[3], s[4]),
        4 => (1, s[2], s[3]),
        _ => return Err(shape_err(name, "[O, I, kt, k, k] or [O, I, k, k]", s)),
    };
    if kh != kw || kt == 0 || kt > 3 {
        return Err(shape_err(
            name,
            "square spatial taps, 1..=3 temporal taps",
            s,
        ));
    }
    let v = ConvView {
        weight: &c.weight.data,
        bias: &c.bias.data,
        out: s[0],
        inp: s[1],
        kt,
        k: kh,
    };
    v.check(name)?;
    Ok(v)
}

fn res_view<'a>(b: &'a ResBlock<HostTensor>, name: &str) -> Result<ResView<'a>> {
    Ok(ResView {
        norm1: &b.norm1.data,
        conv1: conv_view(&b.conv1, &format!("{name}.conv1"))?,
        norm2: &b.norm2.data,
        conv2: conv_view(&b.conv2, &format!("{name}.conv2"))?,
        shortcut: match &b.shortcut {
            Some(s) => Some(conv_view(s, &format!("{name}.conv_shortcut"))?),
            None => None,
        },
    })
}

fn up_view<'a>(b: &'a UpBlock<HostTensor>, name: &str) -> Result<UpView<'a>> {
    let resnets = b
        .resnets
        .iter()
        .enumerate()
        .map(|(j, r)| res_view(r, &format!("{name}.resnets.{j}")))
        .collect::<Result<Vec<_>>>()?;
    let out = resnets
        .last()
        .map(|r| r.conv2.out)
        .ok_or_else(|| shape_err(&format!("{name}.resnets"), "at least one block", &[0]))?;
    let upsampler = match &b.upsampler {
        Some(u) => Some(UpsampleView {
            conv: conv_view(&u.conv, &format!("{name}.upsampler.resample.1"))?,
            time_conv: match &u.time_conv {
                Some(t) => Some(conv_view(t, &format!("{name}.upsampler.time_conv"))?),
                None => None,
            },
        }),
        None => None,
    };
    Ok(UpView {
        resnets,
        upsampler,
        out,
    })
}

/// The decoder (and `post_quant_conv`) as views of [`DecoderWeights`].
#[derive(Debug, Clone)]
pub struct Decoder<'a> {
    pub post_quant_conv: ConvView<'a>,
    pub conv_in: ConvView<'a>,
    pub mid_res: [ResView<'a>; 2],
    pub attn_norm: &'a [f32],
    pub attn_qkv: ConvView<'a>,
    pub attn_proj: ConvView<'a>,
    pub up_blocks: Vec<UpView<'a>>,
    pub norm_out: &'a [f32],
    pub conv_out: ConvView<'a>,
    /// The unpatchify side.
    pub patch: usize,
}

impl<'a> Decoder<'a> {
    /// Views of the typed weights ([`super::weights::build_decoder`]).
    pub fn new(cfg: &WanVaeConfig, w: &'a DecoderWeights<HostTensor>) -> Result<Self> {
        let m = "decoder.mid_block";
        let a = &w.mid.attn;
        Ok(Decoder {
            post_quant_conv: conv_view(&w.post_quant_conv, "post_quant_conv")?,
            conv_in: conv_view(&w.conv_in, "decoder.conv_in")?,
            mid_res: [
                res_view(&w.mid.res0, &format!("{m}.resnets.0"))?,
                res_view(&w.mid.res1, &format!("{m}.resnets.1"))?,
            ],
            attn_norm: &a.norm.data,
            attn_qkv: conv_view(&a.to_qkv, &format!("{m}.attentions.0.to_qkv"))?,
            attn_proj: conv_view(&a.proj, &format!("{m}.attentions.0.proj"))?,
            up_blocks: w
                .up_blocks
                .iter()
                .enumerate()
                .map(|(i, b)| up_view(b, &format!("decoder.up_blocks.{i}")))
                .collect::<Result<_>>()?,
            norm_out: &w.norm_out.data,
            conv_out: conv_view(&w.conv_out, "decoder.conv_out")?,
            patch: cfg.patch_size.max(1),
        })
    }

    /// Output frames of `n` latent frames: `1 + ft (n - 1)`, `ft` the
    /// product of the temporal factors (4 for Wan2.2).
    pub fn out_frames(&self, n: usize) -> usize {
        let ft: usize = self
            .up_blocks
            .iter()
            .filter(|b| b.upsampler.is_some_and(|u| u.time_conv.is_some()))
            .map(|_| 2)
            .product();
        if n == 0 {
            0
        } else {
            1 + ft * (n - 1)
        }
    }

    /// `WanDecoder3d.forward` on one chunk.
    pub fn chunk(&self, x: &Clip, cache: &mut FeatCache, first_chunk: bool) -> Result<Clip> {
        cache.start_chunk();
        let mut x = cached_conv(self.conv_in, x, cache)?;
        x = res_block(&self.mid_res[0], &x, cache)?;
        x = attention(&x, self.attn_norm, self.attn_qkv, self.attn_proj)?;
        x = res_block(&self.mid_res[1], &x, cache)?;
        for b in &self.up_blocks {
            x = up_block(b, &x, cache, first_chunk)?;
        }
        cached_conv(self.conv_out, &norm_silu(&x, self.norm_out)?, cache)
    }

    /// `_decode(z)` before the unpatchify and clamp: `post_quant_conv`, then
    /// one chunk per latent frame (the first with `first_chunk`) through one
    /// cache; `out_channels`-channel frames, [`Decoder::out_frames`] of them.
    pub fn decode_patches(&self, z: &Clip) -> Result<Clip> {
        if z.t() == 0 {
            return Err(shape_err(
                "latent",
                "at least one frame",
                &[z.c, 0, z.h, z.w],
            ));
        }
        let x = self.post_quant_conv.frames(z)?;
        let mut cache = FeatCache::new();
        let mut out = Clip::new(self.conv_out.out, 0, 0);
        for (i, f) in x.frames.iter().enumerate() {
            let chunk = Clip {
                frames: vec![f.clone()],
                ..Clip::new(x.c, x.h, x.w)
            };
            let y = self.chunk(&chunk, &mut cache, i == 0)?;
            (out.h, out.w) = (y.h, y.w);
            out.frames.extend(y.frames);
        }
        Ok(out)
    }

    /// `decode(z).sample` of one sample: unpatchified `[3, H, W]` frames
    /// clamped to [-1, 1].
    pub fn decode(&self, z: &Clip) -> Result<Clip> {
        let mut img = unpatchify(&self.decode_patches(z)?, self.patch)?;
        for v in img.frames.iter_mut().flatten() {
            *v = v.clamp(-1.0, 1.0);
        }
        Ok(img)
    }
}

/// `z = latent * std + mean` per channel, in f32 (the normalised latent of
/// SPEC section 11 back in the VAE's space).
pub fn denormalise(latent: &Clip, mean: &[f64], std: &[f64]) -> Result<Clip> {
    if mean.len() != latent.c || std.len() != latent.c {
        return Err(shape_err(
            "latents_mean / latents_std",
            &format!("[{}] each", latent.c),
            &[mean.len(), std.len()],
        ));
    }
    let hw = latent.h * latent.w;
    let mut z = latent.clone();
    for f in z.frames.iter_mut() {
        for c in 0..latent.c {
            let (s, m) = (std[c] as f32, mean[c] as f32);
            for v in &mut f[c * hw..(c + 1) * hw] {
                *v = *v * s + m;
            }
        }
    }
    Ok(z)
}

/// Decode a normalised latent `[z_dim, T, h, w]` (`video.cond_latent` /
/// `video.future_latent` of one sample) to frames `[3, 1 + 4 (T - 1), H, W]`
/// in [-1, 1]: `Decoder::decode(latent * std + mean)`.
pub fn decode_normalised(
    cfg: &WanVaeConfig,
    w: &DecoderWeights<HostTensor>,
    latent: &Clip,
) -> Result<Clip> {
    if latent.c != cfg.z_dim {
        return Err(shape_err(
            "latent",
            &format!("{} channels (z_dim)", cfg.z_dim),
            &[latent.c, latent.t(), latent.h, latent.w],
        ));
    }
    let z = denormalise(latent, &cfg.latents_mean, &cfg.latents_std)?;
    Decoder::new(cfg, w)?.decode(&z)
}
