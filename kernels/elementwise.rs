//! Elementwise kernels: SiLU, SwiGLU, `a x1 + b x2` and row copies.
//!
//! - [`silu_gpu`]: `y[y_offset + i] = SiLU(x[x_offset + i])`, `SiLU(v) = v / (1 + e^-v)`
//!   (the time-embedding MLPs), `i < n`.
//! - [`swiglu_gpu`]: `y[r, c] = SiLU(x[r, c]) * x[r, n + c]` for `r < m`,
//!   `c < n`: x `[m, 2n]` holds the gate (columns `0..n`) and up
//!   (columns `n..2n`) projections of a gated MLP (Qwen3's text MLP
//!   `down(SiLU(gate(h)) * up(h))`), y `[m, n]`.
//! - [`axpby_gpu`]: `y[y_offset + i] = a x1[x1_offset + i] + b x2[x2_offset + i]`
//!   (the VL stream input `(q[map[l]] + z_{l-1}) / 2`, with `y = z` in place).
//! - [`copy_rows_gpu`]: `dst[dst_rows.phys(r), c] = src[src_rows.phys(r), c]`
//!   for `r < m`, `c < cols` (the action stream's state and register rows,
//!   assembled every step; `src` may be a weight of any dtype).
//!
//! All activations are f32. An input may share the output's buffer: it is
//! then read through the output binding (wgpu rejects one buffer bound
//! read-only and read-write in the same dispatch). Its range must equal the
//! output's (in place, element by element) or not overlap it.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{
    self, bind_storage, bind_union, Bound, Dispatch, Family, Gpu, Launch, PipelineKey,
};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Tolerance of [`silu_gpu`] and [`axpby_gpu`] against their f64 references.
/// SiLU is one `exp` (WGSL allows 3 + 2|x| ulp, ~2.5e-6 relative at |x| = 10)
/// and a division (2.5 ulp); `a x1 + b x2` is two roundings on unit-scale
/// data (possibly one, if the compiler fuses it). 1e-5 relative with a 1e-6
/// absolute floor (for SiLU's tiny negative tail and cancellations in axpby)
/// is above both; a wrong element or offset is off by O(1).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-5, 1e-6);

/// Tolerance of [`swiglu_gpu`] against [`swiglu_cpu`]: the SiLU of the gate
/// (within [`TOLERANCE`]'s derivation: one `exp`, 3 + 2|x| ulp, and a
/// division) times `up`, one more rounding (0.5 ulp) that scales the
/// relative error by nothing and the absolute one by `|up|` (unit scale).
/// The same 1e-5 relative / 1e-6 absolute bound holds; a wrong column
/// (gate and up swapped, a row off) is off by O(1).
pub const SWIGLU_TOLERANCE: Tolerance = Tolerance::new(1e-5, 1e-6);

/// [`copy_rows_gpu`] is exact: f16 and bf16 widen to f32 without rounding.
pub const COPY_TOLERANCE: Tolerance = Tolerance::new(0.0, 0.0);

/// Threads per workgroup (one thread per output element).
///
/// Passed to `shaders/elementwise.wgsl` as its `WG` override (every entry point
/// has `@workgroup_size(WG, 1, 1)`); the grid is sized by it.
pub const WG: u32 = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    n: u32,
    cols: u32,
    a: f32,
    b: f32,
    x1_off: u32,
    x2_off: u32,
    y_off: u32,
    _pad0: u32,
    src: [u32; 4],
    dst: [u32; 4],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// `y = SiLU(x)` over `n` elements from element offsets.
#[derive(Debug, Clone, Copy)]
pub struct SiluArgs<'a> {
    pub label: &'a str,
    pub x: &'a Tensor,
    pub x_offset: usize,
    pub y: &'a Tensor,
    pub y_offset: usize,
    pub n: usize,
}

/// `y[r, c] = SiLU(x[r, c]) * x[r, n + c]`: x dense `[m, 2n]` f32 (gate
/// columns `0..n`, up columns `n..2n`), y dense `[m, n]` f32 in another
/// buffer.
#[derive(Debug, Clone, Copy)]
pub struct SwigluArgs<'a> {
    pub label: &'a str,
    pub x: &'a Tensor,
    pub y: &'a Tensor,
    pub m: usize,
    pub n: usize,
}

/// `y = a x1 + b x2` over `n` elements from element offsets.
#[derive(Debug, Clone, Copy)]
pub struct AxpbyArgs<'a> {
    pub label: &'a str,
    pub a: f32,
    pub x1: &'a Tensor,
    pub x1_offset: usize,
    pub b: f32,
    pub x2: &'a Tensor,
    pub x2_offset: usize,
    pub y: &'a Tensor,
    pub y_offset: usize,
    pub n: usize,
}

/// `m` rows of `cols` elements from `src` (any weight dtype) to `dst` (f32).
#[derive(Debug, Clone, Copy)]
pub struct CopyRowsArgs<'a> {
    pub label: &'a str,
    pub src: &'a Tensor,
    pub src_rows: RowMap,
    pub dst: &'a Tensor,
    pub dst_rows: RowMap,
    pub m: usize,
    pub cols: usize,
}

/// An f32 input of a flat kernel: its binding (None when read through the
/// output binding) and its element offset in whichever binding it is read.
struct Input {
    bound: Option<Bound>,
    off: u32,
}

/// Bind the output `y` and the flat f32 inputs `(name, tensor, element
/// offset)`, reading the ones that share y's buffer through y's binding.
/// Returns y's binding, y's element offset and the inputs.
fn bind_flat(
    gpu: &dyn Gpu,
    k_: &str,
    y: (&str, &Tensor, usize),
    inputs: &[(&str, &Tensor, usize)],
    n: usize,
) -> Result<(Bound, u32, Vec<Input>)> {
    let (yn, yt, yo) = y;
    let y_range = (yt.offset + 4 * yo as u64, yt.offset + 4 * (yo + n) as u64);
    let mut union: Vec<&Tensor> = vec![yt];
    for (name, t, o) in inputs {
        if Arc::ptr_eq(&t.buffer, &yt.buffer) {
            let r = (t.offset + 4 * *o as u64, t.offset + 4 * (*o + n) as u64);
            if n > 0 && r != y_range && r.0 < y_range.1 && y_range.0 < r.1 {
                return Err(Error::arg(
                    k_,
                    *name,
                    format!("`{name}` partially overlaps the output `{yn}` in one buffer; it must be the same range (in place) or disjoint"),
                ));
            }
            union.push(t);
        }
    }
    let (yb, y_off, offs) = if union.len() == 1 {
        let b = bind_storage(gpu, k_, yn, yt)?;
        let off = b.elem_offset;
        (b, off, Vec::new())
    } else {
        let (b, offs) = bind_union(gpu, k_, yn, &union)?;
        (b, offs[0], offs[1..].to_vec())
    };
    let mut aliased = offs.into_iter();
    let mut out = Vec::new();
    for (name, t, o) in inputs {
        if Arc::ptr_eq(&t.buffer, &yt.buffer) {
            let base = aliased
                .next()
                .ok_or_else(|| Error::Internal(format!("{k_}: alias bookkeeping")))?;
            out.push(Input {
                bound: None,
                off: u32_of(k_, name, base as usize + o)?,
            });
        } else {
            let b = bind_storage(gpu, k_, name, t)?;
            let off = u32_of(k_, name, b.elem_offset as usize + o)?;
            out.push(Input {
                bound: Some(b),
                off,
            });
        }
    }
    Ok((yb, u32_of(k_, yn, y_off as usize + yo)?, out))
}

fn check_flat(k_: &str, name: &str, t: &Tensor, offset: usize, n: usize) -> Result<()> {
    t.expect_dtype(k_, name, &[Dtype::F32])?;
    t.expect_len(k_, name, offset + n)
}

#[allow(clippy::too_many_arguments)]
fn build_launch(
    gpu: &dyn Gpu,
    kernel: &'static str,
    label: &str,
    k_: &str,
    key: PipelineKey,
    total: usize,
    params: &Params,
    weight_bytes: u64,
    bindings: Vec<(u32, wgpu::BindingResource<'_>)>,
) -> Result<Dispatch> {
    let label = format!("{kernel}:{label}");
    let groups = gpu::grid(gpu, k_, "n", total.div_ceil(WG as usize))?;
    let ub = gpu::uniform(gpu, &label, params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Other,
            key: key.with("WG", WG),
            workgroups: groups,
            flops: 4 * total as u64,
            weight_bytes,
            params: Some(ub),
            bindings,
        },
    )
}

/// Validate arguments and build the SiLU dispatch.
pub fn silu_gpu(gpu: &dyn Gpu, a: &SiluArgs<'_>) -> Result<Dispatch> {
    let kname = format!("silu `{}`", a.label);
    let k_ = kname.as_str();
    check_flat(k_, "x", a.x, a.x_offset, a.n)?;
    check_flat(k_, "y", a.y, a.y_offset, a.n)?;
    let (yb, y_off, ins) = bind_flat(
        gpu,
        k_,
        ("y", a.y, a.y_offset),
        &[("x", a.x, a.x_offset)],
        a.n,
    )?;
    let params = Params {
        n: u32_of(k_, "n", a.n)?,
        x1_off: ins[0].off,
        y_off,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::ELEMENTWISE, "silu")
        .with("X_IN_Y", ins[0].bound.is_none() as u32);
    let dummy = gpu.dummy();
    let xr = gpu::resource_or(&ins[0].bound, dummy);
    build_launch(
        gpu,
        "silu",
        a.label,
        k_,
        key,
        a.n,
        &params,
        0,
        vec![(1, xr), (2, yb.resource())],
    )
}

/// Validate arguments and build the SwiGLU dispatch (one thread per output
/// element; `Params::n` = m n outputs, `cols` = n).
pub fn swiglu_gpu(gpu: &dyn Gpu, a: &SwigluArgs<'_>) -> Result<Dispatch> {
    let kname = format!("swiglu `{}`", a.label);
    let k_ = kname.as_str();
    if a.n == 0 {
        return Err(Error::arg(k_, "n", "row width must be > 0"));
    }
    let (total, x_len) = match a.m.checked_mul(a.n) {
        Some(t) if t <= usize::MAX / 2 => (t, 2 * t),
        _ => {
            return Err(Error::arg(
                k_,
                "m * n",
                format!("{} * {} overflows", a.m, a.n),
            ))
        }
    };
    check_flat(k_, "x", a.x, 0, x_len)?;
    check_flat(k_, "y", a.y, 0, total)?;
    gpu::check_no_alias(k_, &[("y", a.y)], &[("x", a.x)])?;
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    u32_of(k_, "x", xb.elem_offset as usize + x_len)?;
    u32_of(k_, "y", yb.elem_offset as usize + total)?;
    let params = Params {
        n: total as u32,
        cols: u32_of(k_, "n", a.n)?,
        x1_off: xb.elem_offset,
        y_off: yb.elem_offset,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::ELEMENTWISE, "swiglu");
    build_launch(
        gpu,
        "swiglu",
        a.label,
        k_,
        key,
        total,
        &params,
        0,
        vec![(1, xb.resource()), (2, yb.resource())],
    )
}

/// Validate arguments and build the `a x1 + b x2` dispatch.
pub fn axpby_gpu(gpu: &dyn Gpu, a: &AxpbyArgs<'_>) -> Result<Dispatch> {
    let kname = format!("axpby `{}`", a.label);
    let k_ = kname.as_str();
    check_flat(k_, "x1", a.x1, a.x1_offset, a.n)?;
    check_flat(k_, "x2", a.x2, a.x2_offset, a.n)?;
    check_flat(k_, "y", a.y, a.y_offset, a.n)?;
    if !a.a.is_finite() || !a.b.is_finite() {
        return Err(Error::arg(
            k_,
            "a, b",
            format!("coefficients {} and {} must be finite", a.a, a.b),
        ));
    }
    let (yb, y_off, ins) = bind_flat(
        gpu,
        k_,
        ("y", a.y, a.y_offset),
        &[("x1", a.x1, a.x1_offset), ("x2", a.x2, a.x2_offset)],
        a.n,
    )?;
    let params = Params {
        n: u32_of(k_, "n", a.n)?,
        a: a.a,
        b: a.b,
        x1_off: ins[0].off,
        x2_off: ins[1].off,
        y_off,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::ELEMENTWISE, "axpby")
        .with("X_IN_Y", ins[0].bound.is_none() as u32)
        .with("X2_IN_Y", ins[1].bound.is_none() as u32);
    let dummy = gpu.dummy();
    build_launch(
        gpu,
        "axpby",
        a.label,
        k_,
        key,
        a.n,
        &params,
        0,
        vec![
            (1, gpu::resource_or(&ins[0].bound, dummy)),
            (2, yb.resource()),
            (3, gpu::resource_or(&ins[1].bound, dummy)),
        ],
    )
}

/// Physical element intervals `[start, end)` (bytes in the buffer) of the
/// `m` rows of `cols` elements of a row-mapped tensor.
fn row_intervals(t: &Tensor, rows: RowMap, m: usize, cols: usize) -> Vec<(u64, u64)> {
    let es = t.dtype.size() as u64;
    (0..m)
        .map(|r| {
            let s = t.offset + es * (rows.phys(r) * rows.ld) as u64;
            (s, s + es * cols as u64)
        })
        .collect()
}

/// True when some interval of `a` intersects some interval of `b`.
fn intersects(a: &[(u64, u64)], b: &[(u64, u64)]) -> bool {
    let mut all: Vec<(u64, u64, bool)> = a
        .iter()
        .map(|&(s, e)| (s, e, false))
        .chain(b.iter().map(|&(s, e)| (s, e, true)))
        .collect();
    all.sort_unstable();
    // Sweep keeping the furthest end seen so far of each side.
    let (mut end_a, mut end_b) = (0u64, 0u64);
    for (s, e, is_b) in all {
        if is_b {
            if s < end_a {
                return true;
            }
            end_b = end_b.max(e);
        } else {
            if s < end_b {
                return true;
            }
            end_a = end_a.max(e);
        }
    }
    false
}

/// Validate arguments and build the row copy.
pub fn copy_rows_gpu(gpu: &dyn Gpu, a: &CopyRowsArgs<'_>) -> Result<Dispatch> {
    let kname = format!("copy_rows `{}`", a.label);
    let k_ = kname.as_str();
    a.src
        .expect_dtype(k_, "src", &[Dtype::F32, Dtype::F16, Dtype::BF16])?;
    a.dst.expect_dtype(k_, "dst", &[Dtype::F32])?;
    if a.cols == 0 {
        return Err(Error::arg(k_, "cols", "row width must be > 0"));
    }
    a.src_rows
        .check(k_, "src_rows", "src", a.src, a.m, a.cols)?;
    a.dst_rows
        .check(k_, "dst_rows", "dst", a.dst, a.m, a.cols)?;
    if a.m > a.dst_rows.group && a.dst_rows.group_stride < a.dst_rows.group {
        return Err(Error::arg(
            k_,
            "dst_rows",
            format!(
                "group_stride {} < group {}: destination rows overlap each other",
                a.dst_rows.group_stride, a.dst_rows.group
            ),
        ));
    }
    let total = a.m * a.cols;
    u32_of(k_, "m * cols", total)?;
    let alias = Arc::ptr_eq(&a.src.buffer, &a.dst.buffer);
    let (db, sb, src_elem, dst_elem) = if alias {
        if a.src.dtype != Dtype::F32 {
            return Err(Error::arg(
                k_,
                "src",
                "a source in the destination's buffer must be f32",
            ));
        }
        let si = row_intervals(a.src, a.src_rows, a.m, a.cols);
        let di = row_intervals(a.dst, a.dst_rows, a.m, a.cols);
        if intersects(&si, &di) {
            return Err(Error::arg(
                k_,
                "src",
                "source rows overlap destination rows in one buffer",
            ));
        }
        let (b, offs) = bind_union(gpu, k_, "dst", &[a.dst, a.src])?;
        (b, None, offs[1], offs[0])
    } else {
        let db = bind_storage(gpu, k_, "dst", a.dst)?;
        let sb = bind_storage(gpu, k_, "src", a.src)?;
        let (se, de) = (sb.elem_offset, db.elem_offset);
        (db, Some(sb), se, de)
    };
    let params = Params {
        n: total as u32,
        cols: u32_of(k_, "cols", a.cols)?,
        src: a.src_rows.words(k_, "src_rows", src_elem)?,
        dst: a.dst_rows.words(k_, "dst_rows", dst_elem)?,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::ELEMENTWISE, "copy_rows")
        .with("SRC_IN_Y", alias as u32)
        .with("SRC_DT", a.src.dtype.shader_code().unwrap_or(0));
    let dummy = gpu.dummy();
    let sr = gpu::resource_or(&sb, dummy);
    let weight_bytes = if alias {
        0
    } else {
        (total * a.src.dtype.size()) as u64
    };
    build_launch(
        gpu,
        "copy_rows",
        a.label,
        k_,
        key,
        total,
        &params,
        weight_bytes,
        vec![(2, db.resource()), (4, sr)],
    )
}

/// Plain CPU reference of [`silu_gpu`] on slices (`y[i] = SiLU(x[i])`, f64 inside).
pub fn silu_cpu(x: &[f32], y: &mut [f32]) {
    for (o, &v) in y.iter_mut().zip(x) {
        *o = crate::gemm::silu_cpu(v);
    }
}

/// Plain CPU reference of [`swiglu_gpu`]: `y[r n + c] = SiLU(x[2 r n + c])
/// * x[2 r n + n + c]` for `r < m`, `c < n`, in f64.
pub fn swiglu_cpu(x: &[f32], y: &mut [f32], m: usize, n: usize) {
    for r in 0..m {
        let (gate, up) = x[2 * r * n..2 * (r + 1) * n].split_at(n);
        for ((o, &g), &u) in y[r * n..(r + 1) * n].iter_mut().zip(gate).zip(up) {
            let g = g as f64;
            *o = (g / (1.0 + (-g).exp()) * u as f64) as f32;
        }
    }
}

/// Plain CPU reference of [`axpby_gpu`] on slices (f64 inside).
pub fn axpby_cpu(a: f32, x1: &[f32], b: f32, x2: &[f32], y: &mut [f32]) {
    for ((o, &u), &v) in y.iter_mut().zip(x1).zip(x2) {
        *o = (a as f64 * u as f64 + b as f64 * v as f64) as f32;
    }
}

/// Plain CPU reference of [`copy_rows_gpu`] on dequantized `src`.
pub fn copy_rows_cpu(
    src: &[f32],
    src_rows: RowMap,
    dst: &mut [f32],
    dst_rows: RowMap,
    m: usize,
    cols: usize,
) {
    for r in 0..m {
        let s = src_rows.phys(r) * src_rows.ld;
        let d = dst_rows.phys(r) * dst_rows.ld;
        dst[d..d + cols].copy_from_slice(&src[s..s + cols]);
    }
}

#[cfg(test)]
mod tests {
    use super::intersects;

    #[test]
    fn interval_intersection() {
        assert!(!intersects(&[(0, 4), (8, 12)], &[(4, 8), (12, 16)]));
        assert!(intersects(&[(0, 4), (8, 12)], &[(3, 5)]));
        assert!(intersects(&[(0, 100)], &[(40, 44)]));
        assert!(intersects(&[(40, 44)], &[(0, 100)]));
        assert!(!intersects(&[], &[(0, 1)]));
    }
}
