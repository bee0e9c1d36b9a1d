//! Row reductions: `mean_rows` averages groups of `rows` consecutive logical
//! rows of x `[groups * rows, cols]` (through a [`RowMap`]) into
//! out `[groups, cols]`. Used for the phase head's mean over each sample's
//! action-stream tokens.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// f32 summation of at most a few hundred O(1) rows against an f64 reference.
pub const TOLERANCE: Tolerance = Tolerance::new(1e-5, 1e-6);

/// Threads per workgroup of `mean_rows` (one per output column): must match
/// its `@workgroup_size(64, 1, 1)` in `shaders/reduce.wgsl`.
pub const WG: u32 = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    groups: u32,
    rows: u32,
    cols: u32,
    x_off: u32,
    x_ld: u32,
    x_grp: u32,
    x_gstride: u32,
    out_off: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

#[derive(Debug, Clone, Copy)]
pub struct MeanRowsArgs<'a> {
    pub x: &'a Tensor,
    pub x_rows: RowMap,
    pub out: &'a Tensor,
    pub groups: usize,
    pub rows: usize,
    pub cols: usize,
}

pub fn mean_rows_gpu(gpu: &dyn Gpu, a: &MeanRowsArgs<'_>) -> Result<Dispatch> {
    let k = "mean_rows";
    a.x.expect_dtype(k, "x", &[Dtype::F32])?;
    a.out.expect_dtype(k, "out", &[Dtype::F32])?;
    if a.rows == 0 || a.cols == 0 || a.groups == 0 {
        return Err(Error::arg(k, "rows/cols/groups", "must all be > 0"));
    }
    if a.x_rows.ld < a.cols || a.x_rows.group == 0 {
        return Err(Error::arg(
            k,
            "x_rows",
            format!("ld {} < cols {} or empty group", a.x_rows.ld, a.cols),
        ));
    }
    a.x.expect_len(k, "x", a.x_rows.extent(a.groups * a.rows, a.cols))?;
    a.out.expect_len(k, "out", a.groups * a.cols)?;
    let xb = bind_storage(gpu, k, "x", a.x)?;
    let ob = bind_storage(gpu, k, "out", a.out)?;
    let params = Params {
        groups: a.groups as u32,
        rows: a.rows as u32,
        cols: a.cols as u32,
        x_off: xb.elem_offset + (a.x_rows.first * a.x_rows.ld) as u32,
        x_ld: a.x_rows.ld as u32,
        x_grp: a.x_rows.group.min(u32::MAX as usize) as u32,
        x_gstride: a.x_rows.group_stride as u32,
        out_off: ob.elem_offset,
    };
    gpu::build(
        gpu,
        Launch {
            label: "mean_rows".into(),
            family: Family::Other,
            key: PipelineKey::new(&shaders::REDUCE, "mean_rows"),
            workgroups: [(a.cols as u32).div_ceil(WG), a.groups as u32, 1],
            flops: (a.groups * a.rows * a.cols) as u64,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, k, &params)),
            bindings: vec![(1, xb.resource()), (2, ob.resource())],
        },
    )
}

/// CPU reference (f64 accumulation).
pub fn mean_rows_cpu(
    x: &[f32],
    x_rows: RowMap,
    groups: usize,
    rows: usize,
    cols: usize,
) -> Vec<f32> {
    let mut out = vec![0.0; groups * cols];
    for g in 0..groups {
        for c in 0..cols {
            let s: f64 = (0..rows)
                .map(|i| x[x_rows.phys(g * rows + i) * x_rows.ld + c] as f64)
                .sum();
            out[g * cols + c] = (s / rows as f64) as f32;
        }
    }
    out
}
