//! The Wan2.2 VAE encoder for one frame on the graph layer, in the order
//! and names of [`super::reference`] (its module docs give the math):
//!
//! ```text
//! image [1, 3, H, W] ──patchify──> conv_in ──down_blocks──> mid.res0 ──> mid.attention
//!   ──> mid.res1 ──> norm_out + SiLU ──> conv_out ──> quant_conv ──> quant [1, 2z, h, w]
//!                                                        └─pointwise─> cond [1, z, h, w]
//! ```
//!
//! Activations are frame-major NCHW f32 with one frame; every causal 3-D
//! weight is read through its last temporal tap (the default of
//! [`Conv2d`]). A residual block writes its shortcut (a copy or the 1x1
//! conv) into its output and `conv2` accumulates onto it; a down block
//! writes the `AvgDown3D` shortcut first and the stride-2 conv (or an add,
//! on the last level) accumulates onto it. `mu` is the first `z` channels of
//! `quant`; `cond = (mu - mean) / std` is one pointwise conv of `quant`
//! with weight `diag(1 / std)` over its first `z` channels and bias
//! `-mean / std`.
//!
//! The mid-block attention (single head, head_dim = C) is the channel norm,
//! the pointwise `to_qkv` conv, [`WideAttention`] over the pixels and the
//! pointwise `proj` conv accumulated onto a copy of its input.
//!
//! Each module records under its diffusers path (`vae.encoder.down_blocks.1
//! .resnets.0`), its launches and temporaries by their short names. What
//! the decoder ([`super::dec_forward`]) records alike lives here once: the
//! trace, the temporaries, the convolution helpers, the residual shortcut
//! and the attention block.

use ewam_kernels::conv2d::Geometry;
use ewam_kernels::shuffle::Shuffle;
use ewam_kernels::{Dtype, Error, Result};

use super::config::WanVaeConfig;
use super::weights::{Attention, Conv, DownBlock, EncoderWeights, ResBlock};
use crate::graph::ops::Axpby;
use crate::graph::ops_conv::{ChannelNorm, Conv2d, Resample};
use crate::graph::ops_vae::WideAttention;
use crate::graph::{Graph, Val, HERE};

/// The one section of the recording.
pub const MAIN: &str = "main";

/// The buffers a caller writes or reads.
#[derive(Debug, Clone)]
pub struct EncBufs {
    /// Input `[1, 3, H, W]` in [-1, 1] (persistent).
    pub image: Val,
    /// `quant_conv`'s output `[1, 2z, h, w]`; `mu` its first `z` channels.
    pub quant: Val,
    /// `cond_latent` `[1, z, h, w]`.
    pub cond: Val,
    /// With `trace`: persistent copies of the intermediates, named like the
    /// fixtures' `expected.safetensors` keys (`enc.patchify`, `enc.conv_in`,
    /// `enc.down.{i}`, `enc.mid`, `enc.out`).
    pub trace: Vec<(String, Val)>,
}

/// The intermediates a traced recording keeps (the encoder's, or the
/// decoder's on its first chunk).
pub(super) struct Trace {
    on: bool,
    pub(super) kept: Vec<(String, Val)>,
}

impl Trace {
    pub(super) fn new(on: bool) -> Trace {
        Trace {
            on,
            kept: Vec::new(),
        }
    }

    /// Copy `v` into a persistent buffer named `name` (when on), outside
    /// the model's scopes: the fixtures' key.
    pub(super) fn keep(&mut self, g: &mut Graph, name: &str, v: &Val) {
        if self.on {
            let y = g.unscoped(|g| {
                let y = g.persistent(name, &v.shape, Dtype::F32);
                copy(g, name, v, &y);
                y
            });
            self.kept.push((name.into(), y));
        }
    }
}

/// `[T, C, H, W]` of a frame-major value (zeros for other ranks, which the
/// launchers reject by name).
pub(super) fn dims(v: &Val) -> [usize; 4] {
    match *v.shape.as_slice() {
        [t, c, h, w] => [t, c, h, w],
        _ => [0; 4],
    }
}

/// An f32 temporary `[T, C, H, W]`.
pub(super) fn temp(g: &mut Graph, name: &str, d: [usize; 4]) -> Val {
    g.temp(name, &d, Dtype::F32)
}

/// `y = x` ([`Axpby::copy`]).
pub(super) fn copy(g: &mut Graph, label: &str, x: &Val, y: &Val) {
    g.op(Axpby::copy(label, x, y));
}

/// `y = conv(x) + b` into `y` (`.residual()` for `y +=`).
pub(super) fn conv_op(label: &str, x: &Val, c: &Conv<Val>, y: &Val, geom: Geometry) -> Conv2d {
    Conv2d::new(label, x, &c.weight, y, geom).bias(&c.bias)
}

/// `y = conv(x) + b` into a new temporary named like it.
pub(super) fn conv(
    g: &mut Graph,
    name: &str,
    x: &Val,
    c: &Conv<Val>,
    geom: Geometry,
) -> Result<Val> {
    let [t, _, h, w] = dims(x);
    let cout = c.weight.shape.first().copied().unwrap_or(0);
    let (oh, ow) = geom.out_size(h, w).ok_or_else(|| {
        let large = format!("large enough for {geom:?}");
        Error::shape(g.name(name), "x", large, &x.shape)
    })?;
    let y = temp(g, name, [t, cout, oh, ow]);
    g.op(conv_op(name, x, c, &y, geom));
    Ok(y)
}

/// A residual block's shortcut into its output: the 1x1 `conv_shortcut`
/// where the channels change, else a copy.
pub(super) fn shortcut(g: &mut Graph, x: &Val, r: &ResBlock<Val>, out: &Val) {
    match &r.shortcut {
        Some(s) => {
            g.op(conv_op("conv_shortcut", x, s, out, Geometry::Pointwise));
        }
        None => copy(g, "shortcut", x, out),
    }
}

/// `WanAttentionBlock` into a new temporary named by the scope: `out = x +
/// proj(attn(to_qkv(norm(x))))`, per frame one head of width C over the
/// pixels ([`WideAttention`]).
pub(super) fn attention(g: &mut Graph, x: &Val, a: &Attention<Val>) -> Result<Val> {
    let out = temp(g, HERE, dims(x));
    let n = temp(g, "norm", dims(x));
    g.op(ChannelNorm::new("norm", x, &a.norm, &n));
    let qkv = conv(g, "to_qkv", &n, &a.to_qkv, Geometry::Pointwise)?;
    let o = temp(g, "attn", dims(x));
    g.op(WideAttention::new(HERE, &qkv, &o));
    copy(g, "shortcut", x, &out);
    g.op(conv_op("proj", &o, &a.proj, &out, Geometry::Pointwise).residual());
    Ok(out)
}

/// `y = silu(norm(x))` into a new temporary named like it.
fn norm_silu(g: &mut Graph, name: &str, x: &Val, gamma: &Val) -> Val {
    let y = temp(g, name, dims(x));
    g.op(ChannelNorm::new(name, x, gamma, &y).silu());
    y
}

/// What the encoder's recording reads.
struct Encoder<'a> {
    cfg: &'a WanVaeConfig,
    w: &'a EncoderWeights<Val>,
}

/// Record the single-frame encoder for an `height x width` image; with
/// `trace`, also persistent copies of the intermediates ([`EncBufs::trace`]).
pub fn record(
    g: &mut Graph,
    cfg: &WanVaeConfig,
    wt: &EncoderWeights<Val>,
    height: usize,
    width: usize,
    trace: bool,
) -> Result<EncBufs> {
    let mut tr = Trace::new(trace);
    let (lh, lw) = cfg.latent_hw(height, width)?;
    let p = cfg.patch_size;
    let channels = cfg.in_channels / (p * p);
    let enc = Encoder { cfg, w: wt };
    g.section(MAIN);
    let (image, quant, cond) = g.scope("vae", |g| {
        let image = g.persistent("image", &[1, channels, height, width], Dtype::F32);
        let x0 = temp(g, "patchify", [1, cfg.in_channels, height / p, width / p]);
        g.op(Resample::new("patchify", &image, &x0, Shuffle::patchify()));
        tr.keep(g, "enc.patchify", &x0);
        let out = g.scope("encoder", |g| enc.encoder(g, &mut tr, &x0, (lh, lw)))?;
        let quant = conv(g, "quant_conv", &out, &wt.quant_conv, Geometry::Pointwise)?;
        let cond = enc.normalize(g, &quant)?;
        Ok((image, quant, cond))
    })?;
    Ok(EncBufs {
        image,
        quant,
        cond,
        trace: tr.kept,
    })
}

impl Encoder<'_> {
    /// `WanEncoder3d.forward` on the patchified frame `x`: conv_in, the down
    /// blocks (down to the latent size `hw`), the mid block, norm_out +
    /// SiLU, conv_out.
    fn encoder(&self, g: &mut Graph, tr: &mut Trace, x: &Val, hw: (usize, usize)) -> Result<Val> {
        let wt = self.w;
        let mut h = conv(g, "conv_in", x, &wt.conv_in, Geometry::Same3x3)?;
        tr.keep(g, "enc.conv_in", &h);
        for (i, b) in wt.down_blocks.iter().enumerate() {
            h = g.scope(("down_blocks", i), |g| self.down_block(g, i, &h, b))?;
            tr.keep(g, &format!("enc.down.{i}"), &h);
        }
        let [_, c, hh, ww] = dims(&h);
        if (hh, ww) != hw {
            return Err(Error::shape(
                "wan vae forward",
                "down blocks",
                format!("[1, {c}, {}, {}]", hw.0, hw.1),
                &h.shape,
            ));
        }
        let m = &wt.mid;
        let mid = g.scope("mid_block", |g| {
            let r0 = g.scope(("resnets", 0), |g| self.res_block(g, &h, &m.res0, c))?;
            let a = g.scope(("attentions", 0), |g| attention(g, &r0, &m.attn))?;
            g.scope(("resnets", 1), |g| self.res_block(g, &a, &m.res1, c))
        })?;
        tr.keep(g, "enc.mid", &mid);
        let n = norm_silu(g, "norm_out", &mid, &wt.norm_out);
        let out = conv(g, "conv_out", &n, &wt.conv_out, Geometry::Same3x3)?;
        tr.keep(g, "enc.out", &out);
        Ok(out)
    }

    /// `WanResidualBlock` into a new temporary `[1, cout, h, w]` named by
    /// the scope: `out = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))`.
    fn res_block(&self, g: &mut Graph, x: &Val, r: &ResBlock<Val>, cout: usize) -> Result<Val> {
        let [t, _, h, w] = dims(x);
        let out = temp(g, HERE, [t, cout, h, w]);
        shortcut(g, x, r, &out);
        let n1 = norm_silu(g, "norm1", x, &r.norm1);
        let c1 = conv(g, "conv1", &n1, &r.conv1, Geometry::Same3x3)?;
        let n2 = norm_silu(g, "norm2", &c1, &r.norm2);
        g.op(conv_op("conv2", &n2, &r.conv2, &out, Geometry::Same3x3).residual());
        Ok(out)
    }

    /// One `WanResidualDownBlock` (level `i`) on the first chunk: the
    /// `AvgDown3D` shortcut, the residual blocks, the stride-2 conv (the
    /// `time_conv` only fills the causal cache on the first chunk) onto it.
    fn down_block(&self, g: &mut Graph, i: usize, x: &Val, b: &DownBlock<Val>) -> Result<Val> {
        let cfg = self.cfg;
        let [_, cin, h, w] = dims(x);
        let cout = cfg.encoder_dims()[i + 1];
        let (ft, fs) = (cfg.down_factor_t(i), cfg.down_factor_s(i));
        let s = temp(g, "avg_shortcut", [1, cout, h / fs, w / fs]);
        match fs {
            2 => {
                let op = Shuffle::avg_down(cin, cout, ft);
                g.op(Resample::new("avg_shortcut", x, &s, op));
            }
            1 if ft == 1 && cin == cout => copy(g, "avg_shortcut", x, &s),
            _ => {
                return Err(Error::arg(
                    "wan vae forward",
                    "down block",
                    format!("level {i}: AvgDown3D {cin} -> {cout} with factors t {ft}, s {fs}"),
                ))
            }
        }
        let mut cur = x.clone();
        for (j, r) in b.resnets.iter().enumerate() {
            cur = g.scope(("resnets", j), |g| self.res_block(g, &cur, r, cout))?;
        }
        match &b.downsampler {
            Some(d) => {
                let down = conv_op(
                    "downsampler.resample.1",
                    &cur,
                    &d.conv,
                    &s,
                    Geometry::Down3x3,
                );
                g.op(down.residual());
            }
            None => {
                g.op(Axpby::new("add_shortcut", 1.0, &cur, 1.0, &s, &s));
            }
        }
        Ok(s)
    }

    /// The `cond = (mu - mean) / std` map as a pointwise conv of `quant`:
    /// weight `[z, 2z, 1, 1]` `diag(1 / std)` on the first `z` inputs, bias
    /// `-mean / std`.
    fn normalize(&self, g: &mut Graph, quant: &Val) -> Result<Val> {
        let cfg = self.cfg;
        let z = cfg.z_dim;
        if cfg.latents_mean.len() != z || cfg.latents_std.len() != z {
            return Err(Error::arg(
                "wan vae forward",
                "latents_mean / latents_std",
                format!("{z} values each"),
            ));
        }
        let mut wt = vec![0f32; z * 2 * z];
        let mut bias = vec![0f32; z];
        for k in 0..z {
            let (m, s) = (cfg.latents_mean[k] as f32, cfg.latents_std[k] as f32);
            wt[k * 2 * z + k] = 1.0 / s;
            bias[k] = -m / s;
        }
        let weight = g.constant_f32("normalize.weight", &[z, 2 * z, 1, 1], wt);
        let bias = g.constant_f32("normalize.bias", &[z], bias);
        let c = Conv { weight, bias };
        conv(g, "normalize", quant, &c, Geometry::Pointwise)
    }
}
