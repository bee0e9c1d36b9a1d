//! Per-head q/k RMS norm and rotate-half RoPE, fused and in place
//! (Qwen3 / Qwen3-VL attention inputs).
//!
//! On `m` logical rows of `heads * head_dim` f32 values addressed through a
//! [`RowMap`] (the Q or K block of a fused qkv row buffer, so `ld` may exceed
//! the width), for every row `r` and head `h`, with `y` the head's
//! `head_dim = d` values:
//!
//! - norm (optional, Qwen3's `q_norm` / `k_norm`): `y <- y / sqrt(mean(y^2)
//!   + eps) * w`, the mean over the head's `d` values only and `w [d]`
//!   (f32, f16 or bf16) shared by all heads. This differs from
//!   [`crate::rope`], which normalises across heads.
//! - RoPE (optional, the Llama / Qwen rotate-half convention): for `i < d/2`
//!   with `(c, s) = table[r][i]`, `y'[i] = y[i] c - y[i + d/2] s` and
//!   `y'[i + d/2] = y[i + d/2] c + y[i] s`. The table is f32 `[m, d/2, 2]` of
//!   `(cos, sin)`, one row per logical row (the caller composes the
//!   positions: Qwen3-VL's interleaved mRoPE for the LLM, the 2-D vision
//!   RoPE for the vision tower), which is transformers' `cos`/`sin` of width
//!   `d` with its duplicated halves stored once.
//!
//! At least one of the two is present. `d` is even and at most
//! [`MAX_HEAD_DIM`].

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Tolerance of [`head_norm_rope_gpu`] against [`head_norm_rope_cpu`] (f64
/// inside, rounded once). For unit data (`|x| <= 1`, `|w| <= 1`): the f32 sum
/// of squares over at most 256 values (per-thread fma chains, then a tree)
/// has a relative error of at most a few 1e-7 (`n u` bounds it by 1.5e-5 in
/// the worst case, but the chains are at most `d / (2 TPH)` long and the tree
/// `log2 TPH` deep); `1 / sqrt` adds two roundings, `x * inv * w` two more,
/// so a normalised value of magnitude up to `sqrt(d)` (all mass on one
/// element; ~1.7 for uniform data) is good to ~1e-6 relative. The rotation
/// adds two products and a sum, ~3 ulps of `|a| + |b|` (both sides read the
/// same f32 table, so its own rounding cancels). Measured worst on llvmpipe
/// over `tests/kernel_head_rope.rs` (rows scaled 0.03..7.5, head_dim 8..256):
/// 9.5e-7 absolute on outputs up to ~10, 3.6e-7 at 16/8 heads x 128. 1e-5 relative /
/// absolute leaves a 10x margin for adapters with 2.5-ulp division and
/// sqrt; a wrong pair, head, half or row is off by O(1).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-5, 1e-5);

/// Largest head_dim: the kernel has no per-head storage, so this only bounds
/// the table and weight sizes the launcher accepts (Qwen3-VL uses 64 and 128).
pub const MAX_HEAD_DIM: usize = 256;

/// Threads per head the tests sweep besides the adapter's choice
/// ([`Layout::auto`]); each is a power of two (1: one thread per head; 128:
/// more threads than pairs, the rest idle).
pub const THREAD_CHOICES: [u32; 4] = [1, 4, 32, 128];

/// Threads per workgroup on GPUs (the `WG` override of
/// `shaders/head_rope.wgsl`): `WG / TPH` heads of one row per workgroup.
pub const WG_GPU: u32 = 64;
/// Threads per workgroup on software adapters: one 8-lane SIMD group, as
/// [`crate::gpu::ROW_THREADS_SOFTWARE`] (every barrier is a coroutine switch
/// per SIMD group there).
pub const WG_SOFTWARE: u32 = crate::gpu::ROW_THREADS_SOFTWARE;
/// Most threads per head [`Layout::auto`] gives a head on GPUs: 32 threads
/// of 2 pairs each for head_dim 128, one warp-sized tree.
pub const TPH_GPU_MAX: u32 = 32;

/// The norm of a launch: the weight `[head_dim]` (f32, f16 or bf16) and eps.
pub type Norm<'a> = (&'a Tensor, f32);

/// Everything a per-head norm + rope launch needs.
#[derive(Debug, Clone, Copy)]
pub struct HeadNormRopeArgs<'a> {
    pub label: &'a str,
    /// f32 rows, normalised and rotated in place.
    pub x: &'a Tensor,
    pub rows: RowMap,
    /// Logical rows.
    pub m: usize,
    pub heads: usize,
    pub head_dim: usize,
    /// RMS norm per head: weight `[head_dim]` shared by all heads, and eps.
    pub norm: Option<Norm<'a>>,
    /// `(cos, sin)` table, f32 `[m', head_dim / 2, 2]` with `m' >= m`, row
    /// `r` for logical row `r`.
    pub table: Option<&'a Tensor>,
    /// Threads per head (a power of two); `None`: [`Layout::auto`].
    pub threads: Option<u32>,
}

/// Threads of one launch: `wg` per workgroup, `tph` per head (powers of two,
/// `tph <= wg`), so a workgroup covers `wg / tph` heads of one row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub wg: u32,
    pub tph: u32,
}

impl Layout {
    /// The adapter's choice for `head_dim`: `tph` the smallest power of two
    /// covering the `head_dim / 2` pairs, at most 8 on software adapters
    /// (one SIMD group per head) and [`TPH_GPU_MAX`] on GPUs; `wg` at least
    /// [`WG_SOFTWARE`] / [`WG_GPU`].
    pub fn auto(gpu: &dyn Gpu, head_dim: usize) -> Layout {
        let software = gpu.adapter_info().device_type == wgpu::DeviceType::Cpu;
        let cap = if software { WG_SOFTWARE } else { TPH_GPU_MAX };
        let pairs = (head_dim / 2).max(1) as u32;
        let tph = pairs.next_power_of_two().min(cap);
        Layout::with_tph(gpu, tph)
    }

    /// `tph` threads per head in a workgroup of `max(tph, base)` threads.
    fn with_tph(gpu: &dyn Gpu, tph: u32) -> Layout {
        let base = if gpu.adapter_info().device_type == wgpu::DeviceType::Cpu {
            WG_SOFTWARE
        } else {
            WG_GPU
        };
        Layout {
            wg: tph.max(base),
            tph,
        }
    }

    /// Heads per workgroup.
    pub fn heads_per_group(&self) -> u32 {
        self.wg / self.tph
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    heads: u32,
    head_dim: u32,
    eps: f32,
    x: [u32; 4],
    w_off: u32,
    tab_off: u32,
    head_groups: u32,
    pad: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// Shapes, dtypes, lengths and eps of a launch; errors name the argument.
fn validate(k_: &str, a: &HeadNormRopeArgs<'_>) -> Result<()> {
    if a.heads == 0 || a.head_dim < 2 || a.head_dim % 2 != 0 || a.head_dim > MAX_HEAD_DIM {
        return Err(Error::arg(
            k_,
            "head_dim",
            format!(
                "heads = {} and head_dim = {} must be > 0, head_dim even and at most \
                 {MAX_HEAD_DIM}",
                a.heads, a.head_dim
            ),
        ));
    }
    if a.norm.is_none() && a.table.is_none() {
        return Err(Error::arg(
            k_,
            "norm",
            "neither a norm nor a rope table: nothing to do",
        ));
    }
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.rows
        .check(k_, "rows", "x", a.x, a.m, a.heads * a.head_dim)?;
    if let Some((w, eps)) = a.norm {
        w.expect_dtype(k_, "norm.weight", &[Dtype::F32, Dtype::F16, Dtype::BF16])?;
        if w.numel() != a.head_dim {
            return Err(Error::shape(
                k_,
                "norm.weight",
                format!("[{}] (head_dim)", a.head_dim),
                &w.shape,
            ));
        }
        if !(eps >= 0.0 && eps.is_finite()) {
            return Err(Error::arg(
                k_,
                "norm.eps",
                format!("{eps} is not a finite non-negative number"),
            ));
        }
    }
    if let Some(t) = a.table {
        let half = a.head_dim / 2;
        t.expect_dtype(k_, "table", &[Dtype::F32])?;
        if t.shape.len() != 3 || t.shape[1] != half || t.shape[2] != 2 || t.shape[0] < a.m {
            return Err(Error::shape(
                k_,
                "table",
                format!("[m >= {}, {half}, 2] (rows, head_dim / 2, cos/sin)", a.m),
                &t.shape,
            ));
        }
    }
    let mut read = Vec::new();
    if let Some((w, _)) = a.norm {
        read.push(("norm.weight", w));
    }
    if let Some(t) = a.table {
        read.push(("table", t));
    }
    check_no_alias(k_, &[("x", a.x)], &read)
}

/// Validate arguments and build the dispatch (one workgroup per row and
/// group of [`Layout::heads_per_group`] heads).
pub fn head_norm_rope_gpu(gpu: &dyn Gpu, a: &HeadNormRopeArgs<'_>) -> Result<Dispatch> {
    let kname = format!("head_norm_rope `{}`", a.label);
    let k_ = kname.as_str();
    validate(k_, a)?;
    let layout = match a.threads {
        None => Layout::auto(gpu, a.head_dim),
        Some(t) => {
            let max = gpu.limits().max_compute_invocations_per_workgroup;
            if !t.is_power_of_two() || t > max {
                return Err(Error::arg(
                    k_,
                    "threads",
                    format!("{t} (a power of two up to {max})"),
                ));
            }
            Layout::with_tph(gpu, t)
        }
    };
    let head_groups = a.heads.div_ceil(layout.heads_per_group() as usize);
    let groups =
        a.m.checked_mul(head_groups)
            .ok_or_else(|| Error::arg(k_, "m", "rows x head groups overflow"))?;

    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let wb = a
        .norm
        .map(|(w, _)| bind_storage(gpu, k_, "norm.weight", w))
        .transpose()?;
    let tb = a
        .table
        .map(|t| bind_storage(gpu, k_, "table", t))
        .transpose()?;
    let params = Params {
        m: u32_of(k_, "m", a.m)?,
        heads: u32_of(k_, "heads", a.heads)?,
        head_dim: u32_of(k_, "head_dim", a.head_dim)?,
        eps: a.norm.map_or(0.0, |n| n.1),
        x: a.rows.words(k_, "rows", xb.elem_offset)?,
        w_off: wb.as_ref().map_or(0, |b| b.elem_offset),
        tab_off: tb.as_ref().map_or(0, |b| b.elem_offset),
        head_groups: u32_of(k_, "head groups", head_groups)?,
        pad: 0,
    };
    let w_dt = a
        .norm
        .map_or(0, |(w, _)| w.dtype.shader_code().unwrap_or(0));
    let key = PipelineKey::new(&shaders::HEAD_ROPE, "head_norm_rope")
        .with("WG", layout.wg)
        .with("TPH", layout.tph)
        .with("W_DT", w_dt)
        .with("NORM", if a.norm.is_some() { 1.0 } else { 0.0 })
        .with("ROPE", if a.table.is_some() { 1.0 } else { 0.0 });
    let label = format!("head_norm_rope:{}", a.label);
    let workgroups = gpu::grid(gpu, k_, "m x head groups", groups)?;
    let ub = gpu::uniform(gpu, &label, &params);
    let dummy = gpu.dummy();
    let per_elem = 4 * a.norm.is_some() as u64 + 3 * a.table.is_some() as u64;
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::NormRope,
            key,
            workgroups,
            flops: per_elem * (a.m * a.heads * a.head_dim) as u64,
            weight_bytes: a
                .norm
                .map_or(0, |(w, _)| (a.head_dim * w.dtype.size()) as u64),
            params: Some(ub),
            bindings: vec![
                (1, xb.resource()),
                (2, gpu::resource_or(&wb, dummy)),
                (3, gpu::resource_or(&tb, dummy)),
            ],
        },
    )
}

/// Plain CPU reference on the same physical buffer: f64 inside, each output
/// rounded once. `norm`: the weight (as f32 values) and eps; `table`: f32
/// `[>= m, head_dim / 2, 2]`.
pub fn head_norm_rope_cpu(
    x: &mut [f32],
    rows: RowMap,
    m: usize,
    heads: usize,
    head_dim: usize,
    norm: Option<(&[f32], f32)>,
    table: Option<&[f32]>,
) {
    let half = head_dim / 2;
    for r in 0..m {
        for h in 0..heads {
            let y = &mut x[rows.phys(r) * rows.ld + h * head_dim..][..head_dim];
            let mut v: Vec<f64> = y.iter().map(|&e| e as f64).collect();
            if let Some((w, eps)) = norm {
                let ms = v.iter().map(|e| e * e).sum::<f64>() / head_dim as f64;
                let inv = 1.0 / (ms + eps as f64).sqrt();
                for (e, &wi) in v.iter_mut().zip(w) {
                    *e *= inv * wi as f64;
                }
            }
            if let Some(t) = table {
                for i in 0..half {
                    let e = (r * half + i) * 2;
                    let (c, s) = (t[e] as f64, t[e + 1] as f64);
                    let (a, b) = (v[i], v[i + half]);
                    v[i] = a * c - b * s;
                    v[i + half] = b * c + a * s;
                }
            }
            for (o, e) in y.iter_mut().zip(&v) {
                *o = *e as f32;
            }
        }
    }
}

/// A rotate-half `(cos, sin)` table `[positions.len(), head_dim / 2, 2]` for
/// 1-D positions: pair `i` of row `r` is rotated by `positions[r] *
/// theta^(-2i / head_dim)`, computed in f64 and rounded to f32 (the plain
/// Qwen3 text RoPE; tests and callers with their own angles build the table
/// themselves).
pub fn rope_half_table(positions: &[u32], head_dim: usize, theta: f64) -> Vec<f32> {
    let half = head_dim / 2;
    let mut t = Vec::with_capacity(positions.len() * half * 2);
    for &p in positions {
        for i in 0..half {
            let phi = p as f64 * theta.powf(-2.0 * i as f64 / head_dim as f64);
            t.push(phi.cos() as f32);
            t.push(phi.sin() as f32);
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotating a head whose first half is e_0 by angle phi moves it to
    /// (cos phi) e_0 + (sin phi) e_{d/2}: the rotate-half pairing.
    #[test]
    fn cpu_rotates_halves() {
        let d = 8;
        let mut x = vec![0.0f32; d];
        x[0] = 1.0;
        let t = rope_half_table(&[3], d, 10000.0);
        head_norm_rope_cpu(&mut x, RowMap::dense(d), 1, 1, d, None, Some(&t));
        assert!((x[0] - 3f32.cos()).abs() < 1e-6);
        assert!((x[d / 2] - 3f32.sin()).abs() < 1e-6);
        assert!(x[1].abs() < 1e-7 && x[d / 2 + 1].abs() < 1e-7);
    }

    /// The norm is per head: two heads of different scale both come out
    /// with unit RMS.
    #[test]
    fn cpu_norm_is_per_head() {
        let d = 4;
        let mut x = vec![1.0, -1.0, 1.0, -1.0, 10.0, 10.0, -10.0, 10.0];
        let w = vec![1.0f32; d];
        head_norm_rope_cpu(&mut x, RowMap::dense(8), 1, 2, d, Some((&w, 0.0)), None);
        for v in x {
            assert!((v.abs() - 1.0).abs() < 1e-6);
        }
    }
}
