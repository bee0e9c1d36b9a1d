//! Row gathers and row scatters.
//!
//! - [`gather_gpu`]: `y[r] (=|+=) sum_t w[r, t] table[idx[r, t]]` for
//!   `r < m`, `t < taps`: table `[rows, n]` stored f32, f16 or bf16 (a
//!   weight), idx `u32 [m, taps]`, optional weights `f32 [m, taps]` (all 1
//!   without), y f32 rows through a [`RowMap`]. Token-embedding lookup is
//!   `taps = 1` unweighted; Qwen3-VL's bilinear position-embedding
//!   interpolation is `taps = 4` with the bilinear weights, added onto the
//!   patch embeddings ([`Mode::Add`]).
//! - [`scatter_gpu`]: `y[idx[r]] (=|+=) x[r]` for `r < m`: x dense
//!   `[m, n]` f32, idx `u32 [m]` destination rows, y dense `[rows, n]` f32
//!   (image features into the token embeddings; DeepStack adds).
//!
//! Indices are data, so the shaders never trust them: a gather tap whose
//! index is `>= rows` contributes nothing (it is never read), a scatter row
//! whose destination is `>= rows` is skipped. The engine checks host data
//! before upload with [`check_indices`] and [`check_destinations`], which
//! return errors naming the first bad element. Scatter destinations must be
//! distinct (two rows to one destination race); [`check_destinations`]
//! rejects duplicates.
//!
//! A table larger than the adapter's `max_storage_buffer_binding_size`
//! (Qwen3-VL's 151936 x 2048 bf16 token embeddings are 594 MiB; llvmpipe
//! binds 128 MiB) is split into row ranges, one dispatch each: every
//! dispatch runs all outputs, taps outside its rows contribute nothing, the
//! first dispatch stores (in [`Mode::Store`]) and the later ones add.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Threads per workgroup (one thread per output element): the `WG` override
/// of `shaders/gather.wgsl` (`@workgroup_size(WG, 1, 1)` on both entry
/// points); the grid is sized by it.
pub const WG: u32 = 64;

/// Tolerance of weighted or multi-tap gathers against [`gather_cpu`] (f64):
/// the shader sums `taps` products in f32, each product and each addition
/// rounding by at most u = 2^-24 of its magnitude, so the error is at most
/// about `taps * u * sum_t |w_t table_t|` (plus one rounding of `y + acc`
/// in Add mode, u |y + acc|). For taps = 4 and unit-scale data (|w|,
/// |table|, |y| <= 1) that is 4 * 6e-8 * 4 + 6e-8 * 5 < 1.3e-6 absolute,
/// and relative to the output the same ~taps * u (when nothing cancels).
/// 1e-6 relative with a 2e-6 absolute floor covers both; a wrong row or
/// weight is off by O(1).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-6, 2e-6);

/// Unweighted single-tap gathers and every scatter are exact: the value is
/// decoded (f16 and bf16 widen to f32 without rounding) and stored, or added
/// to y once, an f32 addition that rounds exactly as the reference's f64
/// sum rounded to f32 does.
pub const EXACT: Tolerance = Tolerance::new(0.0, 0.0);

/// How a gather or scatter writes y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// `y = value`
    Store,
    /// `y += value`
    Add,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    total: u32,
    n: u32,
    taps: u32,
    row0: u32,
    rows: u32,
    table_off: u32,
    idx_off: u32,
    w_off: u32,
    x_off: u32,
    add: u32,
    _pad: [u32; 2],
    y: [u32; 4],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// `y[r] (=|+=) sum_t w[r, t] table[idx[r, t]]` over `m` rows of `n`.
#[derive(Debug, Clone, Copy)]
pub struct GatherArgs<'a> {
    pub label: &'a str,
    /// `[rows, n]` (last dimension `n`), f32, f16 or bf16.
    pub table: &'a Tensor,
    /// `u32 [m, taps]`, dense.
    pub idx: &'a Tensor,
    /// `f32 [m, taps]`, dense; `None`: every weight is 1.
    pub weights: Option<&'a Tensor>,
    /// f32 output rows (a buffer none of the inputs live in).
    pub y: &'a Tensor,
    pub y_rows: RowMap,
    pub m: usize,
    pub taps: usize,
    pub n: usize,
    pub mode: Mode,
    /// Cap on the bytes of table one dispatch binds (defaults to the
    /// adapter's `max_storage_buffer_binding_size`); lowered by tests to
    /// force splits.
    pub max_table_binding: Option<u64>,
}

impl<'a> GatherArgs<'a> {
    /// Unweighted dense store of `m` rows of `taps` taps from a `[rows, n]`
    /// table (`n` its last dimension).
    pub fn new(
        label: &'a str,
        table: &'a Tensor,
        idx: &'a Tensor,
        y: &'a Tensor,
        m: usize,
        taps: usize,
    ) -> Self {
        let n = table.dim_from_end(0);
        GatherArgs {
            label,
            table,
            idx,
            weights: None,
            y,
            y_rows: RowMap::dense(n),
            m,
            taps,
            n,
            mode: Mode::Store,
            max_table_binding: None,
        }
    }
}

/// `y[idx[r]] (=|+=) x[r]` over `m` rows of `n`.
#[derive(Debug, Clone, Copy)]
pub struct ScatterArgs<'a> {
    pub label: &'a str,
    /// f32 `[m, n]`, dense.
    pub x: &'a Tensor,
    /// `u32 [m]` destination rows of y, distinct.
    pub idx: &'a Tensor,
    /// f32 `[rows, n]`, dense (`rows = numel / n`).
    pub y: &'a Tensor,
    pub m: usize,
    pub n: usize,
    pub mode: Mode,
}

/// Host check of gather indices before upload: every `idx[i] < rows`; the
/// error names the first element that is not.
pub fn check_indices(idx: &[u32], rows: usize) -> Result<()> {
    match idx.iter().position(|&j| j as usize >= rows) {
        None => Ok(()),
        Some(i) => Err(Error::arg(
            "gather",
            "idx",
            format!(
                "element {i} is {}, not below the table's {rows} rows",
                idx[i]
            ),
        )),
    }
}

/// Host check of scatter destinations before upload: every `idx[i] < rows`
/// and no two equal (the shader's writes would race); the error names the
/// first element out of range, or the two positions of the first repeated
/// destination.
pub fn check_destinations(idx: &[u32], rows: usize) -> Result<()> {
    if let Some(i) = idx.iter().position(|&d| d as usize >= rows) {
        return Err(Error::arg(
            "scatter",
            "idx",
            format!(
                "destination {i} is row {}, not below y's {rows} rows",
                idx[i]
            ),
        ));
    }
    let mut sorted: Vec<(u32, usize)> = idx.iter().copied().zip(0..).collect();
    sorted.sort_unstable();
    match sorted.windows(2).find(|w| w[0].0 == w[1].0) {
        None => Ok(()),
        Some(w) => Err(Error::arg(
            "scatter",
            "idx",
            format!(
                "destinations {} and {} are both row {}; destinations must be distinct",
                w[0].1, w[1].1, w[0].0
            ),
        )),
    }
}

/// Checks of [`gather_gpu`]'s arguments; returns the table's rows.
fn check_gather(k_: &str, a: &GatherArgs<'_>) -> Result<usize> {
    a.table
        .expect_dtype(k_, "table", &[Dtype::F32, Dtype::F16, Dtype::BF16])?;
    a.idx.expect_dtype(k_, "idx", &[Dtype::U32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    if a.n == 0 || a.table.dim_from_end(0) != a.n || a.table.numel() == 0 {
        return Err(Error::shape(
            k_,
            "table",
            format!("[rows, {}] with rows > 0", a.n),
            &a.table.shape,
        ));
    }
    if a.taps == 0 {
        return Err(Error::arg(k_, "taps", "taps per row must be > 0"));
    }
    let taps_total =
        a.m.checked_mul(a.taps)
            .ok_or_else(|| Error::arg(k_, "m * taps", "overflows"))?;
    a.idx.expect_len(k_, "idx", taps_total)?;
    if let Some(w) = a.weights {
        w.expect_dtype(k_, "weights", &[Dtype::F32])?;
        w.expect_len(k_, "weights", taps_total)?;
    }
    a.y_rows.check(k_, "y_rows", "y", a.y, a.m, a.n)?;
    if a.m > a.y_rows.group && a.y_rows.group_stride < a.y_rows.group {
        return Err(Error::arg(
            k_,
            "y_rows",
            format!(
                "group_stride {} < group {}: output rows overlap each other",
                a.y_rows.group_stride, a.y_rows.group
            ),
        ));
    }
    let mut read = vec![("table", a.table), ("idx", a.idx)];
    if let Some(w) = a.weights {
        read.push(("weights", w));
    }
    check_no_alias(k_, &[("y", a.y)], &read)?;
    Ok(a.table.numel() / a.n)
}

/// Table rows one dispatch binds, so that its binding fits the adapter.
fn rows_per_dispatch(gpu: &dyn Gpu, k_: &str, a: &GatherArgs<'_>) -> Result<usize> {
    let limits = gpu.limits();
    let align = limits.min_storage_buffer_offset_alignment as u64;
    let cap = a
        .max_table_binding
        .unwrap_or(limits.max_storage_buffer_binding_size)
        .min(limits.max_storage_buffer_binding_size);
    let row_bytes = (a.n * a.table.dtype.size()) as u64;
    let rows = (cap.saturating_sub(align + 4) / row_bytes) as usize;
    if rows == 0 {
        return Err(Error::Limit {
            kernel: k_.to_string(),
            argument: "table".into(),
            limit: "max_storage_buffer_binding_size",
            value: row_bytes,
            max: cap,
        });
    }
    Ok(rows)
}

/// Validate arguments and build the gather: one dispatch per range of table
/// rows that fits a binding (one for any table under the limit).
pub fn gather_gpu(gpu: &dyn Gpu, a: &GatherArgs<'_>) -> Result<Vec<Dispatch>> {
    let kname = format!("gather `{}`", a.label);
    let k_ = kname.as_str();
    let rows = check_gather(k_, a)?;
    if a.m == 0 {
        return Ok(Vec::new());
    }
    let total =
        a.m.checked_mul(a.n)
            .ok_or_else(|| Error::arg(k_, "m * n", "overflows"))?;
    let ib = bind_storage(gpu, k_, "idx", a.idx)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    let wb = a
        .weights
        .map(|w| bind_storage(gpu, k_, "weights", w))
        .transpose()?;
    u32_of(k_, "idx", ib.elem_offset as usize + a.m * a.taps)?;
    let base = Params {
        total: u32_of(k_, "m * n", total)?,
        n: u32_of(k_, "n", a.n)?,
        taps: u32_of(k_, "taps", a.taps)?,
        idx_off: ib.elem_offset,
        w_off: wb.as_ref().map_or(0, |b| b.elem_offset),
        y: a.y_rows.words(k_, "y_rows", yb.elem_offset)?,
        ..Params::default()
    };
    let key = PipelineKey::new(&shaders::GATHER, "gather")
        .with("WG", WG)
        .with("T_DT", a.table.dtype.shader_code().unwrap_or(0))
        .with("WEIGHTED", a.weights.is_some() as u32);
    let groups = gpu::grid(gpu, k_, "m * n", total.div_ceil(WG as usize))?;
    let chunk = rows_per_dispatch(gpu, k_, a)?;
    let dummy = gpu.dummy();
    let mut out = Vec::new();
    let mut r0 = 0usize;
    while r0 < rows {
        let rc = chunk.min(rows - r0);
        let (view, lead) = a.table.rows_view(r0, rc, a.n)?;
        let tb = bind_storage(gpu, k_, "table", &view)?;
        let params = Params {
            row0: u32_of(k_, "table rows", r0)?,
            rows: u32_of(k_, "table rows", rc)?,
            table_off: u32_of(k_, "table", tb.elem_offset as usize + lead)?,
            add: (a.mode == Mode::Add || r0 > 0) as u32,
            ..base
        };
        let label = if r0 == 0 && rc == rows {
            format!("gather:{}", a.label)
        } else {
            format!("gather:{}[rows {}..{}]", a.label, r0, r0 + rc)
        };
        let ub = gpu::uniform(gpu, &label, &params);
        out.push(gpu::build(
            gpu,
            Launch {
                label,
                family: Family::Other,
                key: key.clone(),
                workgroups: groups,
                flops: 2 * (total * a.taps) as u64,
                weight_bytes: if r0 == 0 {
                    (total * a.taps * a.table.dtype.size()) as u64
                } else {
                    0
                },
                params: Some(ub),
                bindings: vec![
                    (1, tb.resource()),
                    (2, ib.resource()),
                    (3, gpu::resource_or(&wb, dummy)),
                    (4, yb.resource()),
                ],
            },
        )?);
        r0 += rc;
    }
    Ok(out)
}

/// Validate arguments and build the scatter dispatch.
pub fn scatter_gpu(gpu: &dyn Gpu, a: &ScatterArgs<'_>) -> Result<Dispatch> {
    let kname = format!("scatter `{}`", a.label);
    let k_ = kname.as_str();
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.idx.expect_dtype(k_, "idx", &[Dtype::U32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    if a.n == 0 {
        return Err(Error::arg(k_, "n", "row width must be > 0"));
    }
    let total =
        a.m.checked_mul(a.n)
            .ok_or_else(|| Error::arg(k_, "m * n", "overflows"))?;
    a.x.expect_len(k_, "x", total)?;
    a.idx.expect_len(k_, "idx", a.m)?;
    a.y.expect_len(k_, "y", a.n)?;
    check_no_alias(k_, &[("y", a.y)], &[("x", a.x), ("idx", a.idx)])?;
    let rows = a.y.numel() / a.n;
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let ib = bind_storage(gpu, k_, "idx", a.idx)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    u32_of(k_, "x", xb.elem_offset as usize + total)?;
    u32_of(k_, "idx", ib.elem_offset as usize + a.m)?;
    u32_of(k_, "y", yb.elem_offset as usize + rows * a.n)?;
    let params = Params {
        total: u32_of(k_, "m * n", total)?,
        n: u32_of(k_, "n", a.n)?,
        rows: u32_of(k_, "y rows", rows)?,
        idx_off: ib.elem_offset,
        x_off: xb.elem_offset,
        add: (a.mode == Mode::Add) as u32,
        y: RowMap::dense(a.n).words(k_, "y", yb.elem_offset)?,
        ..Params::default()
    };
    let label = format!("scatter:{}", a.label);
    let groups = gpu::grid(gpu, k_, "m * n", total.div_ceil(WG as usize).max(1))?;
    let ub = gpu::uniform(gpu, &label, &params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Other,
            key: PipelineKey::new(&shaders::GATHER, "scatter").with("WG", WG),
            workgroups: groups,
            flops: total as u64,
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![(2, ib.resource()), (4, yb.resource()), (5, xb.resource())],
        },
    )
}

/// Plain CPU reference of [`gather_gpu`] on a dequantized `[rows, n]` table
/// (`rows = table.len() / n`), sums in f64; taps at or past `rows` add
/// nothing, as in the shader.
#[allow(clippy::too_many_arguments)]
pub fn gather_cpu(
    table: &[f32],
    idx: &[u32],
    weights: Option<&[f32]>,
    y: &mut [f32],
    y_rows: RowMap,
    m: usize,
    taps: usize,
    n: usize,
    mode: Mode,
) {
    let rows = table.len() / n;
    for r in 0..m {
        let d = y_rows.phys(r) * y_rows.ld;
        for c in 0..n {
            let mut acc = 0.0f64;
            for t in 0..taps {
                let j = idx[r * taps + t] as usize;
                if j < rows {
                    let w = weights.map_or(1.0, |w| w[r * taps + t] as f64);
                    acc += w * table[j * n + c] as f64;
                }
            }
            y[d + c] = match mode {
                Mode::Store => acc as f32,
                Mode::Add => (y[d + c] as f64 + acc) as f32,
            };
        }
    }
}

/// Plain CPU reference of [`scatter_gpu`]: `y[idx[r] n + c] (=|+=) x[r n +
/// c]`, destinations at or past `y.len() / n` skipped.
pub fn scatter_cpu(x: &[f32], idx: &[u32], y: &mut [f32], m: usize, n: usize, mode: Mode) {
    let rows = y.len() / n;
    for r in 0..m {
        let d = idx[r] as usize;
        if d >= rows {
            continue;
        }
        for c in 0..n {
            let v = x[r * n + c];
            let o = &mut y[d * n + c];
            *o = match mode {
                Mode::Store => v,
                Mode::Add => (*o as f64 + v as f64) as f32,
            };
        }
    }
}
