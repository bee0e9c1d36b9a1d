//! RMS norm over the channel axis of NCHW frames: Wan's `WanRMS_norm`
//! (`channel_first`, `F.normalize(x, dim=1) * sqrt(C) * gamma + bias`),
//! optionally fused with the SiLU that follows it in every residual block
//! and in the encoder/decoder heads:
//!
//! `y[f, c, q] = act(x[f, c, q] / max(||x[f, :, q]||_2, 1e-12) * sqrt(C) *
//! gamma[c] + bias[c])` for frames `f < F`, channels `c < C`, pixels
//! `q < P`: x, y f32 `[F, C, P]` (P = H*W), gamma and bias `[C]` (any shape
//! of C elements, e.g. diffusers' `(C, 1, 1)`) stored f32, f16 or bf16,
//! `act` SiLU or the identity. One thread per (frame, pixel)
//! (`shaders/channel_norm.wgsl`).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Threads per workgroup, one per (frame, pixel): the `WG` override of
/// `shaders/channel_norm.wgsl`.
pub const WG: u32 = 64;

/// F.normalize's floor on the norm.
pub const EPS: f32 = 1e-12;

/// Tolerance of [`channel_norm_gpu`] against [`channel_norm_cpu`] (f64) for
/// `c` channels and unit-scale gamma/bias.
///
/// The shader sums the C squares in f32: all terms are positive, so the
/// recursive sum errs by at most `u sum_j S_j <= u C S_C / 2` in the worst
/// case (u = 2^-24), a relative `C u / 2` on the sum and `C u / 4` on its
/// square root. The scale `sqrt(C) / norm` (a square root and a division),
/// the two products and the bias add five roundings (5u); SiLU's `exp` (a
/// few ulp) and division add about 4u relative to its argument, which the
/// function amplifies by `|1 + v (1 - sigmoid v)|` <= 1.3 for v >= -1 and
/// leaves tiny in absolute terms below (|SiLU| <= 0.28 there). Doubling the
/// sum, `(C / 2 + 20) u` relative, 3.9e-5 at C = 640 (the typical error is
/// `sqrt(C) u`, 1.5e-6); outputs are O(1) (`x sqrt(C) / ||x||` has unit RMS
/// over the channels) so the same figure serves as the absolute floor near
/// zero. A wrong channel, pixel or gamma is off by O(1).
pub fn tolerance(c: usize) -> Tolerance {
    let t = (c as f32 / 2.0 + 20.0) * (f32::EPSILON / 2.0);
    Tolerance::new(t, t)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    total: u32,
    c: u32,
    npix: u32,
    _pad0: u32,
    x_off: u32,
    y_off: u32,
    g_off: u32,
    b_off: u32,
    scale: f32,
    eps: f32,
    _pad1: [u32; 2],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// One channel norm over `frames` frames of `channels x pixels`.
#[derive(Debug, Clone, Copy)]
pub struct ChannelNormArgs<'a> {
    pub label: &'a str,
    /// f32 `[F, C, P]` (at least `F*C*P` elements, dense).
    pub x: &'a Tensor,
    /// `C` elements, f32, f16 or bf16.
    pub gamma: &'a Tensor,
    /// `C` elements, f32, f16 or bf16.
    pub bias: Option<&'a Tensor>,
    /// f32 `[F, C, P]` (a buffer none of the inputs live in).
    pub y: &'a Tensor,
    pub frames: usize,
    pub channels: usize,
    pub pixels: usize,
    /// SiLU after the norm.
    pub silu: bool,
}

/// Validate arguments and build the norm dispatch.
pub fn channel_norm_gpu(gpu: &dyn Gpu, a: &ChannelNormArgs<'_>) -> Result<Dispatch> {
    let kname = format!("channel_norm `{}`", a.label);
    let k_ = kname.as_str();
    let wdt = [Dtype::F32, Dtype::F16, Dtype::BF16];
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    a.gamma.expect_dtype(k_, "gamma", &wdt)?;
    if a.channels == 0 || a.pixels == 0 {
        return Err(Error::arg(
            k_,
            "x",
            format!(
                "channels ({}) and pixels ({}) must be > 0",
                a.channels, a.pixels
            ),
        ));
    }
    let cols = a.frames.checked_mul(a.pixels);
    let total = cols
        .and_then(|t| t.checked_mul(a.channels))
        .ok_or_else(|| Error::arg(k_, "F * C * P", "overflows"))?;
    a.x.expect_len(k_, "x", total)?;
    a.y.expect_len(k_, "y", total)?;
    let per_channel = |name: &str, t: &Tensor| {
        if t.numel() == a.channels {
            Ok(())
        } else {
            Err(Error::shape(
                k_,
                name,
                format!("{} elements", a.channels),
                &t.shape,
            ))
        }
    };
    per_channel("gamma", a.gamma)?;
    let mut read = vec![("x", a.x), ("gamma", a.gamma)];
    if let Some(b) = a.bias {
        b.expect_dtype(k_, "bias", &wdt)?;
        per_channel("bias", b)?;
        read.push(("bias", b));
    }
    check_no_alias(k_, &[("y", a.y)], &read)?;
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    let gb = bind_storage(gpu, k_, "gamma", a.gamma)?;
    let bb = a
        .bias
        .map(|b| bind_storage(gpu, k_, "bias", b))
        .transpose()?;
    u32_of(k_, "x", xb.elem_offset as usize + total)?;
    u32_of(k_, "y", yb.elem_offset as usize + total)?;
    let threads = cols.unwrap_or(0);
    let params = Params {
        total: u32_of(k_, "F * P", threads)?,
        c: u32_of(k_, "C", a.channels)?,
        npix: u32_of(k_, "P", a.pixels)?,
        x_off: xb.elem_offset,
        y_off: yb.elem_offset,
        g_off: gb.elem_offset,
        b_off: bb.as_ref().map_or(0, |b| b.elem_offset),
        scale: (a.channels as f32).sqrt(),
        eps: EPS,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::CHANNEL_NORM, "channel_norm")
        .with("WG", WG)
        .with("G_DT", a.gamma.dtype.shader_code().unwrap_or(0))
        .with(
            "B_DT",
            a.bias.and_then(|b| b.dtype.shader_code()).unwrap_or(0),
        )
        .with("HAS_BIAS", a.bias.is_some() as u32)
        .with("SILU", a.silu as u32);
    let groups = gpu::grid(gpu, k_, "F * P", threads.div_ceil(WG as usize).max(1))?;
    let label = format!("channel_norm:{}", a.label);
    let ub = gpu::uniform(gpu, &label, &params);
    let dummy = gpu.dummy();
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::NormRope,
            key,
            workgroups: groups,
            flops: 5 * total as u64,
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![
                (1, xb.resource()),
                (2, gb.resource()),
                (3, gpu::resource_or(&bb, dummy)),
                (4, yb.resource()),
            ],
        },
    )
}

/// Plain CPU reference of [`channel_norm_gpu`] in f64 (gamma and bias
/// dequantized, `C` elements each).
#[allow(clippy::too_many_arguments)]
pub fn channel_norm_cpu(
    x: &[f32],
    gamma: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    frames: usize,
    channels: usize,
    pixels: usize,
    silu: bool,
) {
    let scale = (channels as f64).sqrt();
    for f in 0..frames {
        let base = f * channels * pixels;
        for q in 0..pixels {
            let ss: f64 = (0..channels)
                .map(|c| (x[base + c * pixels + q] as f64).powi(2))
                .sum();
            let inv = scale / ss.sqrt().max(EPS as f64);
            for c in 0..channels {
                let e = base + c * pixels + q;
                let mut v = x[e] as f64 * inv * gamma[c] as f64;
                v += bias.map_or(0.0, |b| b[c] as f64);
                if silu {
                    v /= 1.0 + (-v).exp();
                }
                y[e] = v as f32;
            }
        }
    }
}
