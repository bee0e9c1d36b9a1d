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

use ewam_kernels::conv2d::Geometry;
use ewam_kernels::shuffle::Shuffle;
use ewam_kernels::{Dtype, Error, Result};

use super::config::WanVaeConfig;
use super::weights::{Attention, Conv, DownBlock, EncoderWeights, ResBlock};
use crate::graph::ops::Axpby;
use crate::graph::ops_conv::{ChannelNorm, Conv2d, Resample};
use crate::graph::ops_vae::WideAttention;
use crate::graph::{Graph, Val};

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

/// The intermediates kept by a traced recording.
struct Trace {
    on: bool,
    kept: Vec<(String, Val)>,
}

impl Trace {
    /// Copy `v` into a persistent buffer named `name` (when on).
    fn keep(&mut self, g: &mut Graph, name: &str, v: &Val) {
        if self.on {
            let y = g.persistent(name, &v.shape, Dtype::F32);
            copy(g, name, v, &y);
            self.kept.push((name.into(), y));
        }
    }
}

/// `[1, c, h, w]` temporary.
fn temp(g: &mut Graph, name: &str, c: usize, h: usize, w: usize) -> Val {
    g.temp(name, &[1, c, h, w], Dtype::F32)
}

/// `(channels, h, w)` of a `[1, C, H, W]` value.
fn chw(v: &Val) -> (usize, usize, usize) {
    match *v.shape.as_slice() {
        [_, c, h, w] => (c, h, w),
        _ => (0, 0, 0),
    }
}

/// `y = conv(x) + b` into a new temporary.
fn conv(g: &mut Graph, label: &str, x: &Val, c: &Conv<Val>, geom: Geometry) -> Result<Val> {
    let (_, h, w) = chw(x);
    let cout = c.weight.shape.first().copied().unwrap_or(0);
    let (oh, ow) = geom
        .out_size(h, w)
        .ok_or_else(|| Error::shape(label, "x", format!("large enough for {geom:?}"), &x.shape))?;
    let y = temp(g, label, cout, oh, ow);
    g.op(Conv2d::new(label, x, &c.weight, &y, geom).bias(&c.bias));
    Ok(y)
}

/// `y = x` ([`Axpby::copy`]).
fn copy(g: &mut Graph, label: &str, x: &Val, y: &Val) {
    g.op(Axpby::copy(label, x, y));
}

/// `y = silu(norm(x))` into a new temporary.
fn norm_silu(g: &mut Graph, label: &str, x: &Val, gamma: &Val) -> Val {
    let (c, h, w) = chw(x);
    let y = temp(g, label, c, h, w);
    g.op(ChannelNorm::new(label, x, gamma, &y).silu());
    y
}

/// `WanResidualBlock` into `out` `[1, Cout, h, w]`:
/// `out = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))`.
pub fn res_block(g: &mut Graph, p: &str, x: &Val, r: &ResBlock<Val>, out: &Val) -> Result<()> {
    match &r.shortcut {
        Some(s) => {
            let l = format!("{p}.conv_shortcut");
            g.op(Conv2d::new(&l, x, &s.weight, out, Geometry::Pointwise).bias(&s.bias));
        }
        None => copy(g, &format!("{p}.shortcut"), x, out),
    }
    let n1 = norm_silu(g, &format!("{p}.norm1"), x, &r.norm1);
    let c1 = conv(g, &format!("{p}.conv1"), &n1, &r.conv1, Geometry::Same3x3)?;
    let n2 = norm_silu(g, &format!("{p}.norm2"), &c1, &r.norm2);
    let l = format!("{p}.conv2");
    g.op(
        Conv2d::new(&l, &n2, &r.conv2.weight, out, Geometry::Same3x3)
            .bias(&r.conv2.bias)
            .residual(),
    );
    Ok(())
}

/// One `WanResidualDownBlock` (level `i`) on the first chunk: the
/// `AvgDown3D` shortcut, the residual blocks, the stride-2 conv (the
/// `time_conv` only fills the causal cache on the first chunk) onto it.
pub fn down_block(
    g: &mut Graph,
    cfg: &WanVaeConfig,
    i: usize,
    x: &Val,
    b: &DownBlock<Val>,
) -> Result<Val> {
    let p = format!("vae.encoder.down_blocks.{i}");
    let (cin, h, w) = chw(x);
    let cout = cfg.encoder_dims()[i + 1];
    let (ft, fs) = (cfg.down_factor_t(i), cfg.down_factor_s(i));
    let s = temp(g, &format!("{p}.avg_shortcut"), cout, h / fs, w / fs);
    match fs {
        2 => {
            let op = Shuffle::avg_down(cin, cout, ft);
            g.op(Resample::new(&format!("{p}.avg_shortcut"), x, &s, op));
        }
        1 if ft == 1 && cin == cout => copy(g, &format!("{p}.avg_shortcut"), x, &s),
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
        let (_, hh, ww) = chw(&cur);
        let out = temp(g, &format!("{p}.resnets.{j}"), cout, hh, ww);
        res_block(g, &format!("{p}.resnets.{j}"), &cur, r, &out)?;
        cur = out;
    }
    match &b.downsampler {
        Some(d) => {
            let l = format!("{p}.downsampler.resample.1");
            g.op(Conv2d::new(&l, &cur, &d.conv.weight, &s, Geometry::Down3x3)
                .bias(&d.conv.bias)
                .residual());
        }
        None => {
            g.op(Axpby::new(
                &format!("{p}.add_shortcut"),
                1.0,
                &cur,
                1.0,
                &s,
                &s,
            ));
        }
    }
    Ok(s)
}

/// `WanAttentionBlock` into `out`: `out = x + proj(attn(to_qkv(norm(x))))`,
/// one head of width C over the `h * w` pixels ([`WideAttention`]).
pub fn mid_attention(g: &mut Graph, p: &str, x: &Val, a: &Attention<Val>, out: &Val) -> Result<()> {
    let (c, h, w) = chw(x);
    let n = temp(g, &format!("{p}.norm"), c, h, w);
    g.op(ChannelNorm::new(&format!("{p}.norm"), x, &a.norm, &n));
    let qkv = conv(
        g,
        &format!("{p}.to_qkv"),
        &n,
        &a.to_qkv,
        Geometry::Pointwise,
    )?;
    let o = temp(g, &format!("{p}.attn"), c, h, w);
    g.op(WideAttention::new(p, &qkv, &o));
    copy(g, &format!("{p}.shortcut"), x, out);
    let l = format!("{p}.proj");
    g.op(
        Conv2d::new(&l, &o, &a.proj.weight, out, Geometry::Pointwise)
            .bias(&a.proj.bias)
            .residual(),
    );
    Ok(())
}

/// The `cond = (mu - mean) / std` map as a pointwise conv of `quant`:
/// weight `[z, 2z, 1, 1]` `diag(1 / std)` on the first `z` inputs, bias
/// `-mean / std`.
fn normalize(g: &mut Graph, cfg: &WanVaeConfig, quant: &Val) -> Result<Val> {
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
    let weight = g.constant_f32("vae.normalize.weight", &[z, 2 * z, 1, 1], wt);
    let bias = g.constant_f32("vae.normalize.bias", &[z], bias);
    let c = Conv { weight, bias };
    conv(g, "vae.normalize", quant, &c, Geometry::Pointwise)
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
    let mut tr = Trace {
        on: trace,
        kept: Vec::new(),
    };
    let (lh, lw) = cfg.latent_hw(height, width)?;
    let p = cfg.patch_size;
    let channels = cfg.in_channels / (p * p);
    g.section(MAIN);
    let image = g.persistent("vae.image", &[1, channels, height, width], Dtype::F32);
    let x0 = temp(g, "vae.patchify", cfg.in_channels, height / p, width / p);
    g.op(Resample::new(
        "vae.patchify",
        &image,
        &x0,
        Shuffle::patchify(),
    ));
    tr.keep(g, "enc.patchify", &x0);
    let mut h = conv(
        g,
        "vae.encoder.conv_in",
        &x0,
        &wt.conv_in,
        Geometry::Same3x3,
    )?;
    tr.keep(g, "enc.conv_in", &h);
    for (i, b) in wt.down_blocks.iter().enumerate() {
        h = down_block(g, cfg, i, &h, b)?;
        tr.keep(g, &format!("enc.down.{i}"), &h);
    }
    let (c, hh, ww) = chw(&h);
    if (hh, ww) != (lh, lw) {
        return Err(Error::shape(
            "wan vae forward",
            "down blocks",
            format!("[1, {c}, {lh}, {lw}]"),
            &h.shape,
        ));
    }
    let m = &wt.mid;
    let r0 = temp(g, "vae.encoder.mid_block.resnets.0", c, lh, lw);
    res_block(g, "vae.encoder.mid_block.resnets.0", &h, &m.res0, &r0)?;
    let p = "vae.encoder.mid_block.attentions.0";
    let attn_out = temp(g, p, c, lh, lw);
    mid_attention(g, p, &r0, &m.attn, &attn_out)?;
    let mid = temp(g, "vae.encoder.mid_block.resnets.1", c, lh, lw);
    res_block(
        g,
        "vae.encoder.mid_block.resnets.1",
        &attn_out,
        &m.res1,
        &mid,
    )?;
    tr.keep(g, "enc.mid", &mid);
    let n = norm_silu(g, "vae.encoder.norm_out", &mid, &wt.norm_out);
    let out = conv(
        g,
        "vae.encoder.conv_out",
        &n,
        &wt.conv_out,
        Geometry::Same3x3,
    )?;
    tr.keep(g, "enc.out", &out);
    let quant = conv(
        g,
        "vae.quant_conv",
        &out,
        &wt.quant_conv,
        Geometry::Pointwise,
    )?;
    let cond = normalize(g, cfg, &quant)?;
    Ok(EncBufs {
        image,
        quant,
        cond,
        trace: tr.kept,
    })
}
