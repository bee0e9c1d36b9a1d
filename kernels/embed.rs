//! Sinusoidal time embedding (SPEC section 3).
//!
//! `emb[r] = [cos(t_r w_0 .. t_r w_{half-1}), sin(t_r w_0 .. t_r w_{half-1})]`
//! (cos first), `half = freq_dim / 2`, `w_j = 10000^(-j / half)`,
//! `t = 1000 sigma` in [0, 1000]. Shapes: times `[m, 3]` f32 pieces
//! ([`time_pieces`], rewritten per step), frequencies `[half, 3]` f32 pieces
//! ([`freq_pieces`], uploaded once), emb `[m, freq_dim]` f32 dense.
//!
//! Accuracy: a plain f32 `t * w_j` is off by up to ~6e-5 rad at t = 1000,
//! and WGSL allows its builtin sin/cos an absolute error of 2^-11. So the
//! host splits t and `w_j / (2 pi)` (computed in f64) into three f32 pieces
//! of at most 12 significant bits ([`split3`]); every product of two pieces
//! is exact in f32 whatever the implementation does with `fma`, the phase
//! in turns is reduced exactly (`p - round(p)`), and the shader evaluates
//! cos/sin of the reduced turn with its own polynomials (see
//! `shaders/embed.wgsl`). The result is within a few 1e-7 of the f64
//! reference over the whole range.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Tolerance of [`timestep_embedding_gpu`] against the f64
/// [`timestep_embedding_cpu`]: absolute 1e-6 (outputs are in [-1, 1]).
/// The exact phase leaves only the final f32 rounding of the reduced turn
/// (3e-8 turns = 2e-7 rad) and the polynomial's rounding (~1e-7): the worst
/// measured on llvmpipe over 381 timesteps in [0, 1000] is 1.9e-7. The same
/// sweep with an f32 phase `t * w_j` is off by 7e-5, 70x over.
pub const TOLERANCE: Tolerance = Tolerance::new(0.0, 1e-6);

/// Threads per workgroup (one thread per (row, frequency) pair).
///
/// Passed to `shaders/embed.wgsl` as its `WG` override (every entry point
/// has `@workgroup_size(WG, 1, 1)`); the grid is sized by it.
pub const WG: u32 = 64;

/// Largest timestep the accuracy claim covers (`t = 1000 sigma`).
pub const T_MAX: f64 = 1000.0;

/// `v` rounded to at most `bits` significant bits (ties away from zero).
fn round_bits(v: f64, bits: i32) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let e = ((v.abs().to_bits() >> 52) & 0x7ff) as i32 - 1023;
    let q = 2f64.powi(e - (bits - 1));
    (v / q).round() * q
}

/// Split `v` into three f32 pieces of at most 12 significant bits each whose
/// sum equals `v` to about 2^-36 relative. Any product of two such pieces has
/// at most 24 significant bits and so is exact in f32.
pub fn split3(v: f64) -> [f32; 3] {
    let a = round_bits(v, 12);
    let b = round_bits(v - a, 12);
    let c = round_bits(v - a - b, 12);
    [a as f32, b as f32, c as f32]
}

/// The `[m, 3]` time pieces of timesteps `t` (f64, in [0, 1000]).
pub fn time_pieces(t: &[f64]) -> Vec<f32> {
    t.iter().flat_map(|&v| split3(v)).collect()
}

/// `w_j = 10000^(-j / half)` in f64.
pub fn freq(j: usize, half: usize) -> f64 {
    10000f64.powf(-(j as f64) / half as f64)
}

/// The `[half, 3]` pieces of `w_j / (2 pi)` (frequencies in turns).
pub fn freq_pieces(freq_dim: usize) -> Vec<f32> {
    let half = freq_dim / 2;
    (0..half)
        .flat_map(|j| split3(freq(j, half) / std::f64::consts::TAU))
        .collect()
}

/// Everything a time-embedding launch needs.
#[derive(Debug, Clone, Copy)]
pub struct TimestepEmbeddingArgs<'a> {
    pub label: &'a str,
    /// `[m, 3]` f32 pieces of the timesteps ([`time_pieces`]).
    pub times: &'a Tensor,
    /// `[freq_dim / 2, 3]` f32 pieces of the frequencies ([`freq_pieces`]).
    pub freqs: &'a Tensor,
    /// `[m, freq_dim]` f32 output (dense rows).
    pub out: &'a Tensor,
    pub m: usize,
    pub freq_dim: usize,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    half: u32,
    t_off: u32,
    f_off: u32,
    y_off: u32,
    _pad: [u32; 3],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// Validate arguments and build the dispatch.
pub fn timestep_embedding_gpu(gpu: &dyn Gpu, a: &TimestepEmbeddingArgs<'_>) -> Result<Dispatch> {
    let kname = format!("timestep_embedding `{}`", a.label);
    let k_ = kname.as_str();
    if a.freq_dim == 0 || a.freq_dim % 2 != 0 {
        return Err(Error::arg(
            k_,
            "freq_dim",
            format!("{} must be even and > 0", a.freq_dim),
        ));
    }
    let half = a.freq_dim / 2;
    for (name, t) in [("times", a.times), ("freqs", a.freqs), ("out", a.out)] {
        t.expect_dtype(k_, name, &[Dtype::F32])?;
    }
    if a.times.numel() < 3 * a.m || a.times.dim_from_end(0) != 3 {
        return Err(Error::shape(
            k_,
            "times",
            format!("[{}, 3] (time_pieces)", a.m),
            &a.times.shape,
        ));
    }
    if a.freqs.numel() != 3 * half || a.freqs.dim_from_end(0) != 3 {
        return Err(Error::shape(
            k_,
            "freqs",
            format!("[{half}, 3] (freq_pieces)"),
            &a.freqs.shape,
        ));
    }
    a.out.expect_len(k_, "out", a.m * a.freq_dim)?;
    gpu::check_no_alias(
        k_,
        &[("out", a.out)],
        &[("times", a.times), ("freqs", a.freqs)],
    )?;
    let tb = bind_storage(gpu, k_, "times", a.times)?;
    let fb = bind_storage(gpu, k_, "freqs", a.freqs)?;
    let yb = bind_storage(gpu, k_, "out", a.out)?;
    let params = Params {
        m: u32_of(k_, "m", a.m)?,
        half: u32_of(k_, "freq_dim", half)?,
        t_off: tb.elem_offset,
        f_off: fb.elem_offset,
        y_off: yb.elem_offset,
        _pad: [0; 3],
    };
    u32_of(k_, "m * freq_dim", a.m * a.freq_dim)?;
    let label = format!("timestep_embedding:{}", a.label);
    let groups = gpu::grid(
        gpu,
        k_,
        "m * freq_dim / 2",
        (a.m * half).div_ceil(WG as usize),
    )?;
    let ub = gpu::uniform(gpu, &label, &params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Other,
            key: PipelineKey::new(&shaders::EMBED, "timestep_embedding").with("WG", WG),
            workgroups: groups,
            flops: 40 * (a.m * half) as u64,
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![(1, tb.resource()), (2, fb.resource()), (3, yb.resource())],
        },
    )
}

/// Plain CPU reference in f64: `[m, freq_dim]`.
pub fn timestep_embedding_cpu(t: &[f64], freq_dim: usize) -> Vec<f32> {
    let half = freq_dim / 2;
    let mut out = vec![0.0f32; t.len() * freq_dim];
    for (r, &tv) in t.iter().enumerate() {
        for j in 0..half {
            let phi = tv * freq(j, half);
            out[r * freq_dim + j] = phi.cos() as f32;
            out[r * freq_dim + half + j] = phi.sin() as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pieces are short enough for exact f32 products and long enough
    /// together to carry t and w_j / (2 pi) to 2^-35 relative.
    #[test]
    fn split3_pieces_are_short_and_sum_back() {
        let mut vals = vec![0.0, 1.0, 1000.0, 999.999_999, 0.123_456_789, 1e-3, 4095.5];
        vals.extend((0..128).map(|j| freq(j, 128) / std::f64::consts::TAU));
        for v in vals {
            let p = split3(v);
            for &x in &p {
                let x = x as f64;
                if x != 0.0 {
                    let e = ((x.abs().to_bits() >> 52) & 0x7ff) as i32 - 1023;
                    let m = x.abs() / 2f64.powi(e - 11);
                    assert_eq!(m, m.round(), "{v}: piece {x} has more than 12 bits");
                }
            }
            let sum = p.iter().map(|&x| x as f64).sum::<f64>();
            assert!(
                (sum - v).abs() <= v.abs() * 2f64.powi(-35),
                "{v}: pieces sum to {sum}"
            );
        }
    }
}
