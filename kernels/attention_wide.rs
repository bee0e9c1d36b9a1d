//! Single-head attention with a wide head over the pixels of NCHW frames:
//! the Wan2.2 VAE mid block's `WanAttentionBlock` core (head_dim = C = 640
//! at paper size, beyond `attention_gqa`'s 128):
//!
//! `out[f, c, i] = sum_j softmax_j(s_ij) v[f, c, j]`,
//! `s_ij = sum_c' q[f, c', i] k[f, c', j] / sqrt(C)`
//!
//! for frames `f < F`, channels `c < C <= 1024`, pixels `i, j < N` (N =
//! H*W): qkv f32 `[F, 3C, N]` (the 1x1 conv's output: q channels `0..C`, k
//! `C..2C`, v `2C..3C`), out f32 `[F, C, N]`. One workgroup per (frame,
//! query pixel) with an f32 online softmax over key tiles of [`WG`]
//! (`shaders/attention_wide.wgsl`).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Threads per workgroup and keys per tile: the `WG` override of
/// `shaders/attention_wide.wgsl`.
pub const WG: u32 = 64;

/// Largest head (channel count) the shader's workgroup arrays hold (`CMAX`).
pub const MAX_CHANNELS: usize = 1024;

/// Tolerance of [`attention_wide_gpu`] against [`attention_wide_cpu`] (f64)
/// for `c` channels and `n` pixels, inputs with `|q|, |k|, |v| <= 1`.
///
/// A score is a C-term recursive f32 sum of `q_c / sqrt(C) * k_c` (the
/// scale folded into q, one rounding): its error is at most `(C + 1) u
/// sum_c |q_c k_c| / sqrt(C)` (u = 2^-24). For inputs uniform in [-1, 1]
/// `sum_c |q_c k_c|` is about C / 4; allowing C / 2, `ds <= (C + 1)
/// sqrt(C) u / 2`. A common error of all scores of a query cancels in the
/// softmax, so the weights' relative error is at most `2 ds` plus the `exp`
/// (a few ulp) and the sums of p: a tile of at most WG terms and the
/// running `l = l alpha + sum` over `N / WG` tiles, `(WG + N / WG + 8) u`;
/// the same sums accumulate `sum_j p_j v_j`. With `|v| <= 1` the output is
/// within `2 ds + 2 (WG + N / WG + 8) u` absolutely: 9.7e-4 at C = 640, N
/// = 500 (the typical error is far smaller, the score errors being random
/// in sign, ~1e-6). Used as both atol and rtol; a wrong key, channel or
/// frame moves an output by O(1 / sqrt(N)), 0.03 at N = 500 and more below.
pub fn tolerance(c: usize, n: usize) -> Tolerance {
    let u = f32::EPSILON as f64 / 2.0;
    let (c, n) = (c as f64, n as f64);
    let ds = (c + 1.0) * c.sqrt() * u / 2.0;
    let t = 2.0 * ds + 2.0 * (WG as f64 + n / WG as f64 + 8.0) * u;
    Tolerance::new(t as f32, t as f32)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    total: u32,
    c: u32,
    n: u32,
    _pad0: u32,
    qkv_off: u32,
    out_off: u32,
    scale: f32,
    _pad1: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// One wide single-head attention over `frames` frames of `pixels` pixels.
#[derive(Debug, Clone, Copy)]
pub struct WideArgs<'a> {
    pub label: &'a str,
    /// f32 `[F, 3C, N]` (at least `3*F*C*N` elements, dense): q channels
    /// `0..C`, k `C..2C`, v `2C..3C` of each frame.
    pub qkv: &'a Tensor,
    /// f32 `[F, C, N]` (a buffer qkv does not live in).
    pub out: &'a Tensor,
    pub frames: usize,
    pub channels: usize,
    pub pixels: usize,
}

/// Validate arguments and build the attention dispatch.
pub fn attention_wide_gpu(gpu: &dyn Gpu, a: &WideArgs<'_>) -> Result<Dispatch> {
    let kname = format!("attention_wide `{}`", a.label);
    let k_ = kname.as_str();
    a.qkv.expect_dtype(k_, "qkv", &[Dtype::F32])?;
    a.out.expect_dtype(k_, "out", &[Dtype::F32])?;
    if a.channels == 0 || a.pixels == 0 || a.channels > MAX_CHANNELS {
        return Err(Error::arg(
            k_,
            "qkv",
            format!(
                "channels ({}) must be in 1..={MAX_CHANNELS} and pixels ({}) > 0",
                a.channels, a.pixels
            ),
        ));
    }
    let queries = a.frames.checked_mul(a.pixels);
    let total = queries
        .and_then(|t| t.checked_mul(a.channels))
        .ok_or_else(|| Error::arg(k_, "F * C * N", "overflows"))?;
    let total3 = total
        .checked_mul(3)
        .ok_or_else(|| Error::arg(k_, "3 * F * C * N", "overflows"))?;
    a.qkv.expect_len(k_, "qkv", total3)?;
    a.out.expect_len(k_, "out", total)?;
    check_no_alias(k_, &[("out", a.out)], &[("qkv", a.qkv)])?;
    let qb = bind_storage(gpu, k_, "qkv", a.qkv)?;
    let ob = bind_storage(gpu, k_, "out", a.out)?;
    u32_of(k_, "qkv", qb.elem_offset as usize + total3)?;
    u32_of(k_, "out", ob.elem_offset as usize + total)?;
    let groups = queries.unwrap_or(0);
    let params = Params {
        total: u32_of(k_, "F * N", groups)?,
        c: u32_of(k_, "C", a.channels)?,
        n: u32_of(k_, "N", a.pixels)?,
        qkv_off: qb.elem_offset,
        out_off: ob.elem_offset,
        scale: 1.0 / (a.channels as f32).sqrt(),
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::ATTENTION_WIDE, "attention_wide").with("WG", WG);
    let grid = gpu::grid(gpu, k_, "F * N", groups.max(1))?;
    let label = format!("attention_wide:{}", a.label);
    let ub = gpu::uniform(gpu, &label, &params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Attention,
            key,
            workgroups: grid,
            flops: 4 * (total as u64) * a.pixels as u64,
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![(1, qb.resource()), (2, ob.resource())],
        },
    )
}

/// Plain CPU reference of [`attention_wide_gpu`] in f64: `qkv` `[F, 3C, N]`,
/// `out` `[F, C, N]`.
pub fn attention_wide_cpu(
    qkv: &[f32],
    out: &mut [f32],
    frames: usize,
    channels: usize,
    pixels: usize,
) {
    let (c, n) = (channels, pixels);
    let scale = 1.0 / (c as f64).sqrt();
    let mut s = vec![0.0f64; n];
    for f in 0..frames {
        let q = &qkv[f * 3 * c * n..];
        let (k, v) = (&q[c * n..], &q[2 * c * n..]);
        for i in 0..n {
            for (j, sj) in s.iter_mut().enumerate() {
                *sj = (0..c)
                    .map(|ch| q[ch * n + i] as f64 * k[ch * n + j] as f64)
                    .sum::<f64>()
                    * scale;
            }
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            s.iter_mut().for_each(|x| *x = (*x - m).exp());
            let l: f64 = s.iter().sum();
            for ch in 0..c {
                let o: f64 = (0..n).map(|j| s[j] * v[ch * n + j] as f64).sum();
                out[f * c * n + ch * n + i] = (o / l) as f32;
            }
        }
    }
}
