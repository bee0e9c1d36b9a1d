//! Graph ops of the Wan2.2 VAE beyond the convolutions of
//! [`super::ops_conv`]: [`WideAttention`], the mid block's single-head
//! attention core over the pixels of each frame ([`attention_wide_gpu`]):
//!
//! ```ignore
//! g.op(Conv2d::new("vae.encoder.mid_block.attentions.0.to_qkv", &h, &w, &qkv, Geometry::Pointwise).bias(&b));
//! g.op(WideAttention::new("vae.encoder.mid_block.attentions.0", &qkv, &o));
//! ```
//!
//! Frames, channels and pixels default from out's shape, `[F, C, H, W]`
//! or `[C, H, W]` (one frame); `.frames(f).channels(c).pixels(n)` set them
//! for other shapes.

use ewam_kernels::attention_wide::{attention_wide_gpu, WideArgs};
use ewam_kernels::{Dispatch, Result};

use super::kernel::{binds, Kernel};
use super::recorder::Val;
use super::resolve::Env;
use crate::context::Context;

/// `out[f, c, i] = sum_j softmax_j(q[:, i] . k[:, j] / sqrt(C)) v[c, j]`
/// ([`attention_wide_gpu`]): qkv f32 `[F, 3C, H, W]` (q, k, v channel
/// blocks), out f32 `[F, C, H, W]`.
#[derive(Debug, Clone)]
pub struct WideAttention {
    label: String,
    qkv: Val,
    out: Val,
    frames: usize,
    channels: usize,
    pixels: usize,
}

impl WideAttention {
    pub fn new(label: &str, qkv: &Val, out: &Val) -> WideAttention {
        let (frames, channels, pixels) = match *out.shape.as_slice() {
            [f, c, h, w] => (f, c, h * w),
            [c, h, w] => (1, c, h * w),
            _ => (0, 0, 0),
        };
        WideAttention {
            label: label.into(),
            qkv: qkv.clone(),
            out: out.clone(),
            frames,
            channels,
            pixels,
        }
    }
    /// Frames.
    pub fn frames(mut self, f: usize) -> Self {
        self.frames = f;
        self
    }
    /// Channels C (the head dimension; qkv has 3C).
    pub fn channels(mut self, c: usize) -> Self {
        self.channels = c;
        self
    }
    /// Pixels N = H * W per frame.
    pub fn pixels(mut self, n: usize) -> Self {
        self.pixels = n;
        self
    }
}

impl Kernel for WideAttention {
    binds!(qkv, out);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [qkv, out] = env.ts([&self.qkv, &self.out])?;
        let a = WideArgs {
            label: &self.label,
            qkv: &qkv,
            out: &out,
            frames: self.frames,
            channels: self.channels,
            pixels: self.pixels,
        };
        Ok(vec![attention_wide_gpu(ctx, &a)?])
    }
}
