//! Row norms: modulated LayerNorm, affine LayerNorm and RMSNorm.
//!
//! Shapes: x `[M, N]` f32 and y `[M, N]` f32, rows of both addressed through
//! [`RowMap`]s (so a norm can read the future-frame rows of a video stream
//! and write a compact scratch matrix); weights `[N]` (or a `[1, k, N]`
//! modulation tensor) stored f32, f16 or bf16.
//!
//! - [`layernorm_mod_gpu`]: `y[r] = LN(x[r]) * (1 + scale[r]) + shift[r]`
//!   with the per-token vectors of a [`Modulation`]:
//!   `scale[r][c] = mw[weight_scale + c] + table[table_scale + slot[r] * table_ld + c]`
//!   and the same for `shift`. For a block (SPEC section 4) `mw` is
//!   `blocks.{l}.modulation [1, 6, dim]` and the table the e0 rows
//!   `[slots, 6 * dim]` ([`Modulation::block`]); for a head `mw` is
//!   `head.modulation [1, 2, dim]` and the table the e rows `[slots, dim]`
//!   ([`Modulation::head`]).
//! - [`layernorm_affine_gpu`]: `y = LN(x) * w + b`.
//! - [`rmsnorm_gpu`]: `y = x / sqrt(mean(x^2) + eps) * w`.
//!
//! `LN(x) = (x - mean) / sqrt(var + eps)`, biased variance, no affine.
//! Statistics are f32 (per-thread Welford, pairwise combination; see
//! `shaders/norm.wgsl`); the CPU references use f64.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Tolerance of the norms against their f64 CPU references. On unit-scale
/// rows the f32 statistics (Welford per thread, pairwise combination) and the
/// output's few roundings give at most ~1e-6 (measured on llvmpipe, N up to
/// 3072). Rows whose mean is large against their spread lose more, however
/// the statistics are formed: the f32 mean itself is only good to ulp(mean),
/// magnified by 1 / std in the output (7e-6 at mean 30, std 0.58). 2e-5
/// relative / absolute covers that with a 3x margin, while a sum-of-squares
/// variance (4e-4 on those rows) or any indexing error (O(1)) fails.
pub const TOLERANCE: Tolerance = Tolerance::new(2e-5, 2e-5);

/// Threads per row the tests sweep besides the adapter's choice
/// ([`crate::gpu::row_threads`]); each is a power of two.
pub const THREAD_CHOICES: [u32; 3] = [8, 32, 128];

const WEIGHT_DTYPES: &[Dtype] = &[Dtype::F32, Dtype::F16, Dtype::BF16];

/// Input and output of one norm launch.
#[derive(Debug, Clone, Copy)]
pub struct NormArgs<'a> {
    pub label: &'a str,
    /// f32 input rows.
    pub x: &'a Tensor,
    pub x_rows: RowMap,
    /// f32 output rows (a different buffer from every input).
    pub y: &'a Tensor,
    pub y_rows: RowMap,
    /// Logical rows.
    pub m: usize,
    /// Row width (the normalised dimension).
    pub n: usize,
    pub eps: f32,
    /// Threads per row (a power of two); `None`: the adapter's choice.
    pub threads: Option<u32>,
}

impl<'a> NormArgs<'a> {
    /// Dense `[m, n]` rows in and out.
    pub fn new(label: &'a str, x: &'a Tensor, y: &'a Tensor, m: usize, n: usize, eps: f32) -> Self {
        NormArgs {
            label,
            x,
            x_rows: RowMap::dense(n),
            y,
            y_rows: RowMap::dense(n),
            m,
            n,
            eps,
            threads: None,
        }
    }
}

/// The per-token `(1 + scale, shift)` of [`layernorm_mod_gpu`].
#[derive(Debug, Clone, Copy)]
pub struct Modulation<'a> {
    /// Modulation weight (`[1, 6, dim]` or `[1, 2, dim]`), any weight dtype.
    pub weight: &'a Tensor,
    /// Element offsets of the scale and shift chunks in `weight`.
    pub weight_scale: usize,
    pub weight_shift: usize,
    /// f32 table of per-timestep-slot rows.
    pub table: &'a Tensor,
    /// Elements per table row.
    pub table_ld: usize,
    /// Element offsets of the scale and shift parts inside a table row.
    pub table_scale: usize,
    pub table_shift: usize,
    /// u32 slot (table row) of each logical row.
    pub slots: &'a Tensor,
}

impl<'a> Modulation<'a> {
    /// A block's modulation: `m = modulation [1, 6, dim] + e0 [slots, 6 * dim]`,
    /// shift = chunk `shift_chunk`, scale = chunk `shift_chunk + 1` (0/1 for
    /// the attention LN, 3/4 for the FFN LN).
    pub fn block(
        weight: &'a Tensor,
        e0: &'a Tensor,
        slots: &'a Tensor,
        dim: usize,
        shift_chunk: usize,
    ) -> Self {
        Modulation {
            weight,
            weight_scale: (shift_chunk + 1) * dim,
            weight_shift: shift_chunk * dim,
            table: e0,
            table_ld: 6 * dim,
            table_scale: (shift_chunk + 1) * dim,
            table_shift: shift_chunk * dim,
            slots,
        }
    }

    /// A head's modulation: `(shift, scale) = modulation [1, 2, dim] + e`
    /// with the un-projected time embedding rows `e [slots, dim]` added to both.
    pub fn head(weight: &'a Tensor, e: &'a Tensor, slots: &'a Tensor, dim: usize) -> Self {
        Modulation {
            weight,
            weight_scale: dim,
            weight_shift: 0,
            table: e,
            table_ld: dim,
            table_scale: 0,
            table_shift: 0,
            slots,
        }
    }
}

/// CPU form of [`Modulation`] (dequantized weight).
#[derive(Debug, Clone, Copy)]
pub struct ModulationCpu<'a> {
    pub weight: &'a [f32],
    pub weight_scale: usize,
    pub weight_shift: usize,
    pub table: &'a [f32],
    pub table_ld: usize,
    pub table_scale: usize,
    pub table_shift: usize,
    pub slots: &'a [u32],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    m: u32,
    n: u32,
    eps: f32,
    _pad0: u32,
    x: [u32; 4],
    y: [u32; 4],
    w_off: u32,
    b_off: u32,
    tab_scale: u32,
    tab_shift: u32,
    tab_ld: u32,
    slot_off: u32,
    _pad1: [u32; 2],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// Checks and bindings common to the three norms.
struct Common {
    kname: String,
    params: Params,
    xb: gpu::Bound,
    yb: gpu::Bound,
}

fn common(
    gpu: &dyn Gpu,
    kernel: &str,
    a: &NormArgs<'_>,
    inputs: &[(&str, &Tensor)],
) -> Result<Common> {
    let kname = format!("{kernel} `{}`", a.label);
    let k_ = kname.as_str();
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    if a.n == 0 {
        return Err(Error::arg(k_, "n", "row width must be > 0"));
    }
    if !(a.eps >= 0.0 && a.eps.is_finite()) {
        return Err(Error::arg(
            k_,
            "eps",
            format!("{} is not a finite non-negative number", a.eps),
        ));
    }
    a.x_rows.check(k_, "x_rows", "x", a.x, a.m, a.n)?;
    a.y_rows.check(k_, "y_rows", "y", a.y, a.m, a.n)?;
    let mut read = vec![("x", a.x)];
    read.extend_from_slice(inputs);
    check_no_alias(k_, &[("y", a.y)], &read)?;
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    let params = Params {
        m: u32_of(k_, "m", a.m)?,
        n: u32_of(k_, "n", a.n)?,
        eps: a.eps,
        x: a.x_rows.words(k_, "x_rows", xb.elem_offset)?,
        y: a.y_rows.words(k_, "y_rows", yb.elem_offset)?,
        ..Params::default()
    };
    Ok(Common {
        kname,
        params,
        xb,
        yb,
    })
}

/// A weight vector of exactly `[n]` elements.
fn check_vector(k_: &str, argument: &str, t: &Tensor, n: usize) -> Result<()> {
    t.expect_dtype(k_, argument, WEIGHT_DTYPES)?;
    if t.numel() != n {
        return Err(Error::shape(k_, argument, format!("[{n}]"), &t.shape));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn launch(
    gpu: &dyn Gpu,
    kernel: &'static str,
    a: &NormArgs<'_>,
    c: Common,
    w_dt: Dtype,
    b_dt: Dtype,
    weight_bytes: u64,
    extra: Vec<(u32, wgpu::BindingResource<'_>)>,
) -> Result<Dispatch> {
    let label = format!("{kernel}:{}", a.label);
    let key = PipelineKey::new(&shaders::NORM, kernel)
        .with("WG", crate::gpu::row_threads_for(gpu, a.label, a.threads)?)
        .with("W_DT", w_dt.shader_code().unwrap_or(0))
        .with("B_DT", b_dt.shader_code().unwrap_or(0));
    let groups = gpu::grid(gpu, &c.kname, "m", a.m)?;
    let ub = gpu::uniform(gpu, &label, &c.params);
    let mut bindings = vec![(1, c.xb.resource()), (2, c.yb.resource())];
    bindings.extend(extra);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::NormRope,
            key,
            workgroups: groups,
            flops: 8 * (a.m * a.n) as u64,
            weight_bytes,
            params: Some(ub),
            bindings,
        },
    )
}

/// `y[r] = LN(x[r]) * (1 + scale[r]) + shift[r]`; see [`Modulation`].
pub fn layernorm_mod_gpu(gpu: &dyn Gpu, a: &NormArgs<'_>, md: &Modulation<'_>) -> Result<Dispatch> {
    let kname = format!("layernorm_mod `{}`", a.label);
    let k_ = kname.as_str();
    md.weight
        .expect_dtype(k_, "modulation.weight", WEIGHT_DTYPES)?;
    md.weight
        .expect_len(k_, "modulation.weight", md.weight_scale + a.n)?;
    md.weight
        .expect_len(k_, "modulation.weight", md.weight_shift + a.n)?;
    md.table
        .expect_dtype(k_, "modulation.table", &[Dtype::F32])?;
    md.slots
        .expect_dtype(k_, "modulation.slots", &[Dtype::U32])?;
    md.slots.expect_len(k_, "modulation.slots", a.m)?;
    for (name, off) in [
        ("modulation.table_scale", md.table_scale),
        ("modulation.table_shift", md.table_shift),
    ] {
        if off + a.n > md.table_ld {
            return Err(Error::arg(
                k_,
                name,
                format!("{off} + row width {} exceeds table_ld {}", a.n, md.table_ld),
            ));
        }
    }
    if md.table_ld == 0 || md.table.numel() < md.table_ld {
        return Err(Error::shape(
            k_,
            "modulation.table",
            format!("[slots, {}] with slots >= 1", md.table_ld),
            &md.table.shape,
        ));
    }
    let mut c = common(
        gpu,
        "layernorm_mod",
        a,
        &[
            ("modulation.weight", md.weight),
            ("modulation.table", md.table),
            ("modulation.slots", md.slots),
        ],
    )?;
    let wb = bind_storage(gpu, k_, "modulation.weight", md.weight)?;
    let tb = bind_storage(gpu, k_, "modulation.table", md.table)?;
    let sb = bind_storage(gpu, k_, "modulation.slots", md.slots)?;
    c.params.w_off = u32_of(
        k_,
        "modulation.weight_scale",
        wb.elem_offset as usize + md.weight_scale,
    )?;
    c.params.b_off = u32_of(
        k_,
        "modulation.weight_shift",
        wb.elem_offset as usize + md.weight_shift,
    )?;
    c.params.tab_scale = u32_of(
        k_,
        "modulation.table_scale",
        tb.elem_offset as usize + md.table_scale,
    )?;
    c.params.tab_shift = u32_of(
        k_,
        "modulation.table_shift",
        tb.elem_offset as usize + md.table_shift,
    )?;
    c.params.tab_ld = u32_of(k_, "modulation.table_ld", md.table_ld)?;
    c.params.slot_off = sb.elem_offset;
    let weight_bytes = (2 * a.n * md.weight.dtype.size()) as u64;
    launch(
        gpu,
        "layernorm_mod",
        a,
        c,
        md.weight.dtype,
        Dtype::F32,
        weight_bytes,
        vec![(3, wb.resource()), (5, tb.resource()), (6, sb.resource())],
    )
}

/// `y = LN(x) * w + b` with `w`, `b` of `[n]` (any weight dtypes).
pub fn layernorm_affine_gpu(
    gpu: &dyn Gpu,
    a: &NormArgs<'_>,
    w: &Tensor,
    b: &Tensor,
) -> Result<Dispatch> {
    let kname = format!("layernorm_affine `{}`", a.label);
    let k_ = kname.as_str();
    check_vector(k_, "w", w, a.n)?;
    check_vector(k_, "b", b, a.n)?;
    let mut c = common(gpu, "layernorm_affine", a, &[("w", w), ("b", b)])?;
    let wb = bind_storage(gpu, k_, "w", w)?;
    let bb = bind_storage(gpu, k_, "b", b)?;
    c.params.w_off = wb.elem_offset;
    c.params.b_off = bb.elem_offset;
    let weight_bytes = (a.n * (w.dtype.size() + b.dtype.size())) as u64;
    launch(
        gpu,
        "layernorm_affine",
        a,
        c,
        w.dtype,
        b.dtype,
        weight_bytes,
        vec![(3, wb.resource()), (4, bb.resource())],
    )
}

/// `y = x / sqrt(mean(x^2) + eps) * w` with `w` of `[n]` (any weight dtype).
pub fn rmsnorm_gpu(gpu: &dyn Gpu, a: &NormArgs<'_>, w: &Tensor) -> Result<Dispatch> {
    let kname = format!("rmsnorm `{}`", a.label);
    let k_ = kname.as_str();
    check_vector(k_, "w", w, a.n)?;
    let mut c = common(gpu, "rmsnorm", a, &[("w", w)])?;
    let wb = bind_storage(gpu, k_, "w", w)?;
    c.params.w_off = wb.elem_offset;
    let weight_bytes = (a.n * w.dtype.size()) as u64;
    launch(
        gpu,
        "rmsnorm",
        a,
        c,
        w.dtype,
        Dtype::F32,
        weight_bytes,
        vec![(3, wb.resource())],
    )
}

/// f64 mean and biased variance of a row.
fn moments(xr: &[f32]) -> (f64, f64) {
    let n = xr.len() as f64;
    let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    (mean, var)
}

/// Plain CPU reference of [`layernorm_mod_gpu`] (f64 two-pass statistics).
#[allow(clippy::too_many_arguments)]
pub fn layernorm_mod_cpu(
    x: &[f32],
    x_rows: RowMap,
    y: &mut [f32],
    y_rows: RowMap,
    m: usize,
    n: usize,
    eps: f32,
    md: &ModulationCpu<'_>,
) {
    for r in 0..m {
        let xr = &x[x_rows.phys(r) * x_rows.ld..][..n];
        let (mean, var) = moments(xr);
        let rstd = 1.0 / (var + eps as f64).sqrt();
        let t = md.slots[r] as usize * md.table_ld;
        let yo = y_rows.phys(r) * y_rows.ld;
        for c in 0..n {
            let scale =
                md.weight[md.weight_scale + c] as f64 + md.table[md.table_scale + t + c] as f64;
            let shift =
                md.weight[md.weight_shift + c] as f64 + md.table[md.table_shift + t + c] as f64;
            y[yo + c] = ((xr[c] as f64 - mean) * rstd * (1.0 + scale) + shift) as f32;
        }
    }
}

/// Plain CPU reference of [`layernorm_affine_gpu`].
#[allow(clippy::too_many_arguments)]
pub fn layernorm_affine_cpu(
    x: &[f32],
    x_rows: RowMap,
    y: &mut [f32],
    y_rows: RowMap,
    m: usize,
    n: usize,
    eps: f32,
    w: &[f32],
    b: &[f32],
) {
    for r in 0..m {
        let xr = &x[x_rows.phys(r) * x_rows.ld..][..n];
        let (mean, var) = moments(xr);
        let rstd = 1.0 / (var + eps as f64).sqrt();
        let yo = y_rows.phys(r) * y_rows.ld;
        for c in 0..n {
            y[yo + c] = ((xr[c] as f64 - mean) * rstd * w[c] as f64 + b[c] as f64) as f32;
        }
    }
}

/// Plain CPU reference of [`rmsnorm_gpu`].
#[allow(clippy::too_many_arguments)]
pub fn rmsnorm_cpu(
    x: &[f32],
    x_rows: RowMap,
    y: &mut [f32],
    y_rows: RowMap,
    m: usize,
    n: usize,
    eps: f32,
    w: &[f32],
) {
    for r in 0..m {
        let xr = &x[x_rows.phys(r) * x_rows.ld..][..n];
        let ms = xr.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n as f64;
        let inv = 1.0 / (ms + eps as f64).sqrt();
        let yo = y_rows.phys(r) * y_rows.ld;
        for c in 0..n {
            y[yo + c] = (xr[c] as f64 * inv * w[c] as f64) as f32;
        }
    }
}
