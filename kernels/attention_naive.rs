//! Naive masked attention: the materialised baseline the fused kernel is
//! benchmarked against (what `softmax(QK^T + mask) V` costs when written
//! as three dense passes).
//!
//! Shapes: q `[nq, q_ld]` (heads * head_dim used), kv with K rows at 0 and V
//! rows at `v_off`, both `[nk, k_ld]`; mask `[nq, nk]` u32 (1 = visible);
//! scores scratch `[heads, nq, nk]` f32; out `[nq, heads * head_dim]`.
//! Rows with no visible key produce zeros, as in the fused kernel.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};

/// Threads per workgroup of the three passes: must match their
/// `@workgroup_size(64, 1, 1)` in `shaders/attention_naive.wgsl`.
pub const WG: u32 = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    nq: u32,
    nk: u32,
    heads: u32,
    d: u32,
    q_ld: u32,
    k_ld: u32,
    v_off: u32,
    scale: f32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

#[derive(Debug, Clone, Copy)]
pub struct NaiveArgs<'a> {
    pub q: &'a Tensor,
    pub q_ld: usize,
    pub kv: &'a Tensor,
    pub k_ld: usize,
    pub v_off: usize,
    pub mask: &'a Tensor,
    pub scores: &'a Tensor,
    pub out: &'a Tensor,
    pub nq: usize,
    pub nk: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// The three dispatches: scores, row softmax, P V.
pub fn attention_naive_gpu(gpu: &dyn Gpu, a: &NaiveArgs<'_>) -> Result<Vec<Dispatch>> {
    let k = "attention_naive";
    let hd = a.heads * a.head_dim;
    for (name, t) in [
        ("q", a.q),
        ("kv", a.kv),
        ("scores", a.scores),
        ("out", a.out),
    ] {
        t.expect_dtype(k, name, &[Dtype::F32])?;
    }
    a.mask.expect_dtype(k, "mask", &[Dtype::U32])?;
    a.mask.expect_len(k, "mask", a.nq * a.nk)?;
    a.scores.expect_len(k, "scores", a.heads * a.nq * a.nk)?;
    a.out.expect_len(k, "out", a.nq * hd)?;
    a.q.expect_len(k, "q", a.nq.saturating_sub(1) * a.q_ld + hd)?;
    a.kv.expect_len(k, "kv", a.v_off + a.nk.saturating_sub(1) * a.k_ld + hd)?;
    for (name, t) in [
        ("q", a.q),
        ("kv", a.kv),
        ("mask", a.mask),
        ("scores", a.scores),
        ("out", a.out),
    ] {
        if bind_storage(gpu, k, name, t)?.elem_offset != 0 {
            return Err(Error::arg(k, name, "must start at an aligned offset"));
        }
    }
    let params = Params {
        nq: a.nq as u32,
        nk: a.nk as u32,
        heads: a.heads as u32,
        d: a.head_dim as u32,
        q_ld: a.q_ld as u32,
        k_ld: a.k_ld as u32,
        v_off: a.v_off as u32,
        scale: 1.0 / (a.head_dim as f32).sqrt(),
    };
    let (nq, nk, heads) = (a.nq as u32, a.nk as u32, a.heads as u32);
    let passes = [
        (
            "scores",
            [nk.div_ceil(WG), nq, heads],
            2 * (a.nq * a.nk * hd) as u64,
        ),
        ("softmax_rows", [(heads * nq).div_ceil(WG), 1, 1], 0),
        (
            "pv",
            [(hd as u32).div_ceil(WG), nq, 1],
            2 * (a.nq * a.nk * hd) as u64,
        ),
    ];
    let mut out = Vec::new();
    for (entry, groups, flops) in passes {
        let bindings = [
            (1, bind_storage(gpu, k, "q", a.q)?),
            (2, bind_storage(gpu, k, "kv", a.kv)?),
            (3, bind_storage(gpu, k, "mask", a.mask)?),
            (4, bind_storage(gpu, k, "scores", a.scores)?),
            (5, bind_storage(gpu, k, "out", a.out)?),
        ];
        let used: &[u32] = match entry {
            "scores" => &[1, 2, 3, 4],
            "softmax_rows" => &[4],
            _ => &[2, 4, 5],
        };
        let label = format!("attention_naive:{entry}");
        out.push(gpu::build(
            gpu,
            Launch {
                label: label.clone(),
                family: Family::Attention,
                key: PipelineKey::new(&shaders::ATTENTION_NAIVE, entry),
                workgroups: groups,
                flops,
                weight_bytes: 0,
                params: Some(gpu::uniform(gpu, &label, &params)),
                bindings: bindings
                    .iter()
                    .filter(|(i, _)| used.contains(i))
                    .map(|(i, b)| (*i, b.resource()))
                    .collect(),
            },
        )?);
    }
    Ok(out)
}

/// A segmented problem laid out densely for the naive path.
#[derive(Debug, Clone)]
pub struct Dense {
    /// `[nq, width]`, query rows in segment order.
    pub q: Vec<f32>,
    /// `[2, nk, width]`: K rows then V rows (`v_off = nk * width`).
    pub kv: Vec<f32>,
    /// `[nq, nk]`, 1 where the segment lists that key row.
    pub mask: Vec<u32>,
    pub nq: usize,
    pub nk: usize,
    /// For each query row, its (output element offset) in the segmented layout.
    pub o_rows: Vec<usize>,
}

/// Gather the query rows and the distinct key rows of `segs` (f32 inputs)
/// into the dense layout, with the visibility as a mask.
pub fn dense_from_segments(
    inputs: [&[f32]; 5],
    segs: &[crate::attention::QuerySeg],
    width: usize,
) -> Dense {
    use std::collections::HashMap;
    let mut key_index: HashMap<(usize, usize), usize> = HashMap::new();
    let mut keys: Vec<(usize, usize, usize)> = Vec::new();
    for q in segs {
        for k in &q.keys {
            for j in 0..k.rows {
                let id = (k.input, k.k_base + j * k.ld);
                key_index.entry(id).or_insert_with(|| {
                    keys.push((k.input, k.k_base + j * k.ld, k.v_base + j * k.ld));
                    keys.len() - 1
                });
            }
        }
    }
    let nk = keys.len();
    let nq: usize = segs.iter().map(|s| s.rows).sum();
    let mut d = Dense {
        q: Vec::with_capacity(nq * width),
        kv: vec![0.0; 2 * nk * width],
        mask: vec![0; nq * nk],
        nq,
        nk,
        o_rows: Vec::with_capacity(nq),
    };
    for (i, &(s, kb, vb)) in keys.iter().enumerate() {
        d.kv[i * width..][..width].copy_from_slice(&inputs[s][kb..kb + width]);
        d.kv[(nk + i) * width..][..width].copy_from_slice(&inputs[s][vb..vb + width]);
    }
    let mut row = 0;
    for q in segs {
        for r in 0..q.rows {
            let qb = q.q_base + r * q.q_ld;
            d.q.extend_from_slice(&inputs[q.input][qb..qb + width]);
            d.o_rows.push(q.o_base + r * q.o_ld);
            for k in &q.keys {
                for j in 0..k.rows {
                    d.mask[row * nk + key_index[&(k.input, k.k_base + j * k.ld)]] = 1;
                }
            }
            row += 1;
        }
    }
    d
}
