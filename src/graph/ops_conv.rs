//! Graph ops of the Wan2.2 VAE's convolution kernels: [`Conv2d`] (3x3 pad
//! 1, 3x3 stride 2 after the asymmetric `ZeroPad2d(0, 1, 0, 1)`, 1x1; a
//! causal 3-D weight used through one temporal tap; optional fused
//! residual) and [`ChannelNorm`] (RMS norm over the channels of NCHW
//! frames, optionally fused with SiLU) and [`Resample`] (nearest 2x
//! upsample, AvgDown3D / DupUp3D shuffles, patchify / unpatchify). Builder
//! style, like
//! [`super::ops_rows`]:
//!
//! ```ignore
//! g.op(ChannelNorm::new("vae.encoder.down_blocks.0.resnets.0.norm1", &x, &gamma, &h).silu());
//! g.op(Conv2d::new("vae.encoder.down_blocks.0.resnets.0.conv1", &h, &w, &h2, Geometry::Same3x3).bias(&b));
//! g.op(Conv2d::new("....conv2", &h3, &w2, &x, Geometry::Same3x3).bias(&b2).residual());
//! ```
//!
//! Frames and spatial sizes default from x's shape, `[F, C, H, W]` or
//! `[C, H, W]` (one frame); `.frames(f).hw(h, w)` (conv) or
//! `.dims(f, c, p)` (norm) set them for other shapes; a resample always
//! takes them from x's shape.

use ewam_kernels::channel_norm::{channel_norm_gpu, ChannelNormArgs};
use ewam_kernels::conv2d::{conv2d_gpu, Conv2dArgs, Geometry};
use ewam_kernels::shuffle::{shuffle_gpu, Shuffle, ShuffleArgs};
use ewam_kernels::{Dispatch, Result};

use super::kernel::{binds, Kernel};
use super::recorder::Val;
use super::resolve::Env;
use crate::context::Context;

/// `(frames, channels, h, w)` of an `[F, C, H, W]` or `[C, H, W]` value
/// (zeros for other ranks, which the launchers reject by name).
fn nchw(v: &Val) -> (usize, usize, usize, usize) {
    match *v.shape.as_slice() {
        [f, c, h, w] => (f, c, h, w),
        [c, h, w] => (1, c, h, w),
        _ => (0, 0, 0, 0),
    }
}

/// `y (=|+=) conv(x) + b` ([`conv2d_gpu`]): x f32 `[F, Cin, H, W]`, weight
/// `[Cout, Cin, kh, kw]` or a causal `[Cout, Cin, kt, kh, kw]` (tap `kt - 1`
/// unless [`Conv2d::tap`]), optional bias `[Cout]`, y f32 `[F, Cout, Ho, Wo]`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    label: String,
    x: Val,
    weight: Val,
    bias: Option<Val>,
    y: Val,
    geometry: Geometry,
    frames: usize,
    hw: (usize, usize),
    tap: Option<usize>,
    residual: bool,
}

impl Conv2d {
    pub fn new(label: &str, x: &Val, weight: &Val, y: &Val, geometry: Geometry) -> Conv2d {
        let (frames, _, h, w) = nchw(x);
        Conv2d {
            label: label.into(),
            x: x.clone(),
            weight: weight.clone(),
            bias: None,
            y: y.clone(),
            geometry,
            frames,
            hw: (h, w),
            tap: None,
            residual: false,
        }
    }
    /// `[Cout]` bias.
    pub fn bias(mut self, b: &Val) -> Self {
        self.bias = Some(b.clone());
        self
    }
    /// Frames of x.
    pub fn frames(mut self, f: usize) -> Self {
        self.frames = f;
        self
    }
    /// Input height and width.
    pub fn hw(mut self, h: usize, w: usize) -> Self {
        self.hw = (h, w);
        self
    }
    /// Temporal tap of a 3-D weight.
    pub fn tap(mut self, t: usize) -> Self {
        self.tap = Some(t);
        self
    }
    /// `y += conv(x)`.
    pub fn residual(mut self) -> Self {
        self.residual = true;
        self
    }
}

impl Kernel for Conv2d {
    binds!(x, weight, bias, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, w, y] = env.ts([&self.x, &self.weight, &self.y])?;
        let b = env.opt(self.bias.as_ref())?;
        let (h, wd) = self.hw;
        let mut a = Conv2dArgs::new(&self.label, &x, &w, &y, self.frames, h, wd, self.geometry);
        if let Some(t) = self.tap {
            a = a.tap(t);
        }
        a.bias = b.as_ref();
        a.residual = self.residual;
        Ok(vec![conv2d_gpu(ctx, &a)?])
    }
}

/// `y = act(x / max(||x[:, p]||, 1e-12) * sqrt(C) * gamma (+ bias))` over
/// the channels of NCHW frames ([`channel_norm_gpu`]); act SiLU with
/// [`ChannelNorm::silu`], else the identity.
#[derive(Debug, Clone)]
pub struct ChannelNorm {
    label: String,
    x: Val,
    gamma: Val,
    bias: Option<Val>,
    y: Val,
    dims: (usize, usize, usize),
    silu: bool,
}

impl ChannelNorm {
    pub fn new(label: &str, x: &Val, gamma: &Val, y: &Val) -> ChannelNorm {
        let (f, c, h, w) = nchw(x);
        ChannelNorm {
            label: label.into(),
            x: x.clone(),
            gamma: gamma.clone(),
            bias: None,
            y: y.clone(),
            dims: (f, c, h * w),
            silu: false,
        }
    }
    /// `[C]` bias.
    pub fn bias(mut self, b: &Val) -> Self {
        self.bias = Some(b.clone());
        self
    }
    /// `(frames, channels, pixels)`.
    pub fn dims(mut self, frames: usize, channels: usize, pixels: usize) -> Self {
        self.dims = (frames, channels, pixels);
        self
    }
    /// SiLU after the norm.
    pub fn silu(mut self) -> Self {
        self.silu = true;
        self
    }
}

impl Kernel for ChannelNorm {
    binds!(x, gamma, bias, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, g, y] = env.ts([&self.x, &self.gamma, &self.y])?;
        let b = env.opt(self.bias.as_ref())?;
        let (frames, channels, pixels) = self.dims;
        let a = ChannelNormArgs {
            label: &self.label,
            x: &x,
            gamma: &g,
            bias: b.as_ref(),
            y: &y,
            frames,
            channels,
            pixels,
            silu: self.silu,
        };
        Ok(vec![channel_norm_gpu(ctx, &a)?])
    }
}

/// `y = op(x)` ([`shuffle_gpu`]): x f32 `[F, C, H, W]` or `[C, H, W]`, y f32
/// of [`Shuffle::out_dims`] (checked by the launcher), optionally clamped
/// ([`Resample::clamp`]).
#[derive(Debug, Clone)]
pub struct Resample {
    label: String,
    x: Val,
    y: Val,
    op: Shuffle,
    clamp: Option<(f32, f32)>,
}

impl Resample {
    pub fn new(label: &str, x: &Val, y: &Val, op: Shuffle) -> Resample {
        Resample {
            label: label.into(),
            x: x.clone(),
            y: y.clone(),
            op,
            clamp: None,
        }
    }
    /// Clamp the outputs to `[lo, hi]`.
    pub fn clamp(mut self, lo: f32, hi: f32) -> Self {
        self.clamp = Some((lo, hi));
        self
    }
}

impl Kernel for Resample {
    binds!(x, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, y] = env.ts([&self.x, &self.y])?;
        let (frames, channels, h, w) = nchw(&self.x);
        let a = ShuffleArgs {
            label: &self.label,
            x: &x,
            y: &y,
            frames,
            channels,
            h,
            w,
            op: self.op,
            clamp: self.clamp,
        };
        Ok(vec![shuffle_gpu(ctx, &a)?])
    }
}
