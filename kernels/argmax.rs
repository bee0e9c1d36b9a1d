//! Greedy decoding's argmax: `argmax_rows` gives, for each of `rows` rows of
//! logits `x [rows, vocab]` (row stride `x_ld`), the lowest id of a largest
//! value (ties: the lowest id, SPEC section 12; NaN never wins; a row of NaN
//! only gives 0) into `out [rows]` (u32).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};

/// Threads per workgroup (one workgroup per row): must match `WG` and the
/// `@workgroup_size(256, 1, 1)` of `shaders/argmax.wgsl`.
pub const WG: u32 = 256;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    vocab: u32,
    x_off: u32,
    x_ld: u32,
    out_off: u32,
    _pad: [u32; 3],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

#[derive(Debug, Clone, Copy)]
pub struct ArgmaxArgs<'a> {
    /// Logits, f32.
    pub x: &'a Tensor,
    /// Elements between consecutive rows of `x` (>= vocab).
    pub x_ld: usize,
    /// u32 ids `[rows]`.
    pub out: &'a Tensor,
    pub rows: usize,
    pub vocab: usize,
}

pub fn argmax_gpu(gpu: &dyn Gpu, a: &ArgmaxArgs<'_>) -> Result<Dispatch> {
    let k = "argmax_rows";
    a.x.expect_dtype(k, "x", &[Dtype::F32])?;
    a.out.expect_dtype(k, "out", &[Dtype::U32])?;
    if a.rows == 0 || a.vocab == 0 {
        return Err(Error::arg(k, "rows/vocab", "must be > 0"));
    }
    if a.x_ld < a.vocab {
        return Err(Error::arg(
            k,
            "x_ld",
            format!("{} < vocab {}", a.x_ld, a.vocab),
        ));
    }
    if a.vocab > u32::MAX as usize || (a.rows - 1) * a.x_ld + a.vocab > u32::MAX as usize {
        return Err(Error::arg(
            k,
            "x",
            format!("{} rows of {} do not fit 32-bit indices", a.rows, a.x_ld),
        ));
    }
    a.x.expect_len(k, "x", (a.rows - 1) * a.x_ld + a.vocab)?;
    a.out.expect_len(k, "out", a.rows)?;
    let xb = bind_storage(gpu, k, "x", a.x)?;
    let ob = bind_storage(gpu, k, "out", a.out)?;
    let params = Params {
        rows: a.rows as u32,
        vocab: a.vocab as u32,
        x_off: xb.elem_offset,
        x_ld: a.x_ld as u32,
        out_off: ob.elem_offset,
        _pad: [0; 3],
    };
    gpu::build(
        gpu,
        Launch {
            label: k.into(),
            family: Family::Other,
            key: PipelineKey::new(&shaders::ARGMAX, "argmax_rows"),
            workgroups: [a.rows as u32, 1, 1],
            flops: 0,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, k, &params)),
            bindings: vec![(1, xb.resource()), (2, ob.resource())],
        },
    )
}

/// CPU reference: per row the lowest id of a largest value (NaN skipped; a
/// row of NaN only gives 0).
pub fn argmax_cpu(x: &[f32], x_ld: usize, rows: usize, vocab: usize) -> Vec<u32> {
    (0..rows)
        .map(|r| {
            let row = &x[r * x_ld..r * x_ld + vocab];
            let mut best: Option<(f32, usize)> = None;
            for (i, &v) in row.iter().enumerate() {
                if v.is_nan() {
                    continue;
                }
                if best.is_none_or(|(b, _)| v > b) {
                    best = Some((v, i));
                }
            }
            best.map_or(0, |(_, i)| i as u32)
        })
        .collect()
}
