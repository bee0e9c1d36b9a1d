//! Grouped-query flash attention with a key range per query row, for
//! Qwen3-VL's two uses: the vision tower (non-causal within each image,
//! [`block_ranges`]) and the LLM (causal, [`causal_ranges`]).
//!
//! Math, per query row `r` and query head `h` (`0 <= h < heads`), with the
//! K/V head `g = h / (heads / kv_heads)` and `[lo_r, hi_r) = ranges[r]`:
//!
//! ```text
//! out[r, h] = sum_{j in [lo_r, hi_r)} softmax_j(scale * q[r, h] . k[j, g]) v[j, g]
//! ```
//!
//! An empty range gives zeros. `q`, `k`, `v` and `out` are f32 rows through
//! [`RowMap`]s, each with an element column offset ([`Cols`]) at which its
//! head 0 starts, so all three inputs may be column blocks of one fused qkv
//! row buffer (`[q heads | k heads | v heads]`). Statistics are f32 (online
//! softmax: running max and sum per row, accumulator rescaled by
//! `exp(m_old - m_new)`); the CPU reference [`attention_gqa_cpu`] is an f64
//! two-pass softmax.
//!
//! The kernel (`shaders/attention_gqa.wgsl`) runs one workgroup per (query
//! tile of [`BQ`] rows, query head) over key tiles of [`BK`] rows spanning
//! the union of the tile's row ranges only: for causal ranges a tile visits
//! keys `0 .. q0 + BQ`, for block ranges only its image(s).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Query rows per workgroup: must match `BQ` in `shaders/attention_gqa.wgsl`
/// (4 threads per row of its [`WG`]).
pub const BQ: usize = 16;
/// Keys per tile: must match `BK` in `shaders/attention_gqa.wgsl`, whose
/// score and P V code spells out 16 keys as four `vec4`s.
pub const BK: usize = 16;
/// Threads per workgroup: must match `WG` in `shaders/attention_gqa.wgsl`.
pub const WG: usize = 64;
/// Largest head_dim: the shader's accumulator holds 8 `vec4` chunks per
/// thread, 4 threads per row (`array<vec4<f32>, 8>`).
pub const MAX_HEAD_DIM: usize = 128;
/// head_dim must be a multiple: the shader stages and accumulates `vec4`s.
pub const HEAD_DIM_MULTIPLE: usize = 4;

/// Tolerance of [`attention_gqa_gpu`] against [`attention_gqa_cpu`] (f64,
/// two-pass). For unit data (`|q|, |k|, |v| <= 1`, `scale = 1/sqrt(d)`) the
/// f32 scores `scale q.k` (q pre-scaled, one rounding, then a `d`-term dot
/// product: error ~`sqrt(d) u` for random signs, at most `d u |s|`-ish)
/// are off by ~1e-7..1e-6 absolute, which moves each probability by the
/// same relative amount; `exp` adds a few ulps; the running sum and the
/// accumulator are rescaled by `exp(m_old - m_new)` (one more rounding per
/// key tile) and summed over up to `n` keys in tiles of 16. Outputs are
/// convex combinations of V rows, so `|out| <= max |v| = 1` and the
/// absolute error is ~1e-6 of that or less (measured worst on llvmpipe over
/// the sweep of `tests/kernel_attention_gqa.rs`: 1.3e-7). 1e-4 relative /
/// 2e-5 absolute (as [`crate::attention::TOLERANCE`]) leaves a >10x margin;
/// a wrong key, head, group or range boundary moves outputs by O(0.1).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-4, 2e-5);

/// The element column of head 0 in each operand's rows: `q[r, h, d]` sits at
/// `phys(r) * ld + q + h * head_dim + d`, and so on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Cols {
    pub q: usize,
    pub k: usize,
    pub v: usize,
    pub out: usize,
}

/// Everything a GQA attention launch needs.
#[derive(Debug, Clone, Copy)]
pub struct GqaArgs<'a> {
    pub label: &'a str,
    /// f32 query rows (`m` logical rows of `heads * head_dim` from `cols.q`).
    pub q: (&'a Tensor, RowMap),
    /// f32 key rows (`n_keys` logical rows of `kv_heads * head_dim` from
    /// `cols.k`); may be the same tensor as `q` and `v`.
    pub k: (&'a Tensor, RowMap),
    /// f32 value rows, as `k` from `cols.v`.
    pub v: (&'a Tensor, RowMap),
    /// f32 output rows (`m` of `heads * head_dim` from `cols.out`), in a
    /// buffer none of the inputs lives in.
    pub out: (&'a Tensor, RowMap),
    pub cols: Cols,
    /// Query rows.
    pub m: usize,
    pub n_keys: usize,
    pub heads: usize,
    /// K/V heads; `heads % kv_heads == 0`.
    pub kv_heads: usize,
    pub head_dim: usize,
    /// u32 `[m, 2]`: `(lo, hi)`, the key range of each query row
    /// ([`check_ranges`] on the host; the kernel clamps to `[0, n_keys]`).
    pub ranges: &'a Tensor,
    pub scale: f32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n_keys: u32,
    group: u32,
    scale: f32,
    q: [u32; 4],
    k: [u32; 4],
    v: [u32; 4],
    o: [u32; 4],
    r_off: u32,
    pad: [u32; 3],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// `(0, r + 1)` for every row `r < m`: causal attention over `m` keys
/// (`[m, 2]` flat).
pub fn causal_ranges(m: usize) -> Vec<u32> {
    (0..m).flat_map(|r| [0, r as u32 + 1]).collect()
}

/// Block-diagonal ranges: the rows of block `i` (consecutive, `lens[i]`
/// rows each) see exactly the keys of their block, `[start_i, start_i +
/// lens[i])` (the vision tower's per-image attention). `[sum(lens), 2]` flat.
pub fn block_ranges(lens: &[usize]) -> Vec<u32> {
    let mut out = Vec::with_capacity(2 * lens.iter().sum::<usize>());
    let mut start = 0usize;
    for &len in lens {
        for _ in 0..len {
            out.extend([start as u32, (start + len) as u32]);
        }
        start += len;
    }
    out
}

/// Check host ranges against the launch: `2 m` values, `lo <= hi <= n_keys`
/// in every row (errors name the first bad row).
pub fn check_ranges(ranges: &[u32], m: usize, n_keys: usize) -> Result<()> {
    let k_ = "attention_gqa ranges";
    if ranges.len() != 2 * m {
        return Err(Error::shape(
            k_,
            "ranges",
            format!("[{m}, 2] ({} values)", 2 * m),
            &[ranges.len()],
        ));
    }
    for (r, lh) in ranges.chunks_exact(2).enumerate() {
        let (lo, hi) = (lh[0] as usize, lh[1] as usize);
        if lo > hi || hi > n_keys {
            return Err(Error::arg(
                k_,
                "ranges",
                format!("row {r}: [{lo}, {hi}) is not a key range within 0..{n_keys}"),
            ));
        }
    }
    Ok(())
}

/// Bytes of workgroup memory the shader declares for `head_dim`: Q, K and V
/// tiles (`vec4<f32>`), the score tile and the row ranges.
pub fn shared_bytes(head_dim: usize) -> usize {
    4 * ((BQ + 2 * BK) * head_dim + BQ * BK + 2 * BQ + 2)
}

/// Shapes, dtypes, lengths and limits of a launch; errors name the argument.
fn validate(gpu: &dyn Gpu, k_: &str, a: &GqaArgs<'_>) -> Result<()> {
    let d = a.head_dim;
    if d == 0 || d % HEAD_DIM_MULTIPLE != 0 || d > MAX_HEAD_DIM {
        return Err(Error::arg(
            k_,
            "head_dim",
            format!("{d} (a multiple of {HEAD_DIM_MULTIPLE} up to {MAX_HEAD_DIM})"),
        ));
    }
    if a.heads == 0 || a.kv_heads == 0 || a.heads % a.kv_heads != 0 {
        return Err(Error::arg(
            k_,
            "kv_heads",
            format!(
                "heads = {} must be a positive multiple of kv_heads = {}",
                a.heads, a.kv_heads
            ),
        ));
    }
    if !a.scale.is_finite() {
        return Err(Error::arg(
            k_,
            "scale",
            format!("{} is not finite", a.scale),
        ));
    }
    // Key tiles run k0 .. k0 + BK in u32 in the shader.
    if a.n_keys > u32::MAX as usize - BK {
        return Err(Error::arg(k_, "n_keys", format!("{} keys", a.n_keys)));
    }
    let (qw, kw) = (a.heads * d, a.kv_heads * d);
    let operands = [
        ("q", a.q, a.m, a.cols.q + qw),
        ("k", a.k, a.n_keys, a.cols.k + kw),
        ("v", a.v, a.n_keys, a.cols.v + kw),
        ("out", a.out, a.m, a.cols.out + qw),
    ];
    for (name, (t, rows), n, cols) in operands {
        t.expect_dtype(k_, name, &[Dtype::F32])?;
        rows.check(k_, &format!("{name}.rows"), name, t, n, cols)?;
    }
    a.ranges.expect_dtype(k_, "ranges", &[Dtype::U32])?;
    a.ranges.expect_len(k_, "ranges", 2 * a.m)?;
    let need = shared_bytes(d) as u64;
    let max = gpu.limits().max_compute_workgroup_storage_size as u64;
    if need > max {
        return Err(Error::Limit {
            kernel: k_.into(),
            argument: "head_dim".into(),
            limit: "max_compute_workgroup_storage_size",
            value: need,
            max,
        });
    }
    check_no_alias(
        k_,
        &[("out", a.out.0)],
        &[
            ("q", a.q.0),
            ("k", a.k.0),
            ("v", a.v.0),
            ("ranges", a.ranges),
        ],
    )
}

/// Validate arguments and build the dispatch: `ceil(m / BQ) x heads`
/// workgroups.
pub fn attention_gqa_gpu(gpu: &dyn Gpu, a: &GqaArgs<'_>) -> Result<Dispatch> {
    let kname = format!("attention_gqa `{}`", a.label);
    let k_ = kname.as_str();
    validate(gpu, k_, a)?;
    let qb = bind_storage(gpu, k_, "q", a.q.0)?;
    let kb = bind_storage(gpu, k_, "k", a.k.0)?;
    let vb = bind_storage(gpu, k_, "v", a.v.0)?;
    let ob = bind_storage(gpu, k_, "out", a.out.0)?;
    let rb = bind_storage(gpu, k_, "ranges", a.ranges)?;
    let words = |name: &str, rows: RowMap, b: &gpu::Bound, col: usize| {
        let off = u32_of(k_, &format!("{name} column"), b.elem_offset as usize + col)?;
        rows.words(k_, &format!("{name}.rows"), off)
    };
    let params = Params {
        m: u32_of(k_, "m", a.m)?,
        n_keys: u32_of(k_, "n_keys", a.n_keys)?,
        group: u32_of(k_, "heads / kv_heads", a.heads / a.kv_heads)?,
        scale: a.scale,
        q: words("q", a.q.1, &qb, a.cols.q)?,
        k: words("k", a.k.1, &kb, a.cols.k)?,
        v: words("v", a.v.1, &vb, a.cols.v)?,
        o: words("out", a.out.1, &ob, a.cols.out)?,
        r_off: rb.elem_offset,
        pad: [0; 3],
    };
    let label = format!("attention_gqa:{}", a.label);
    let key =
        PipelineKey::new(&shaders::ATTENTION_GQA, "attention_gqa").with("D", a.head_dim as u32);
    let workgroups = [
        u32_of(k_, "query tiles", a.m.div_ceil(BQ))?,
        u32_of(k_, "heads", a.heads)?,
        1,
    ];
    let ub = gpu::uniform(gpu, &label, &params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Attention,
            key,
            workgroups,
            flops: attention_gqa_flops_upper(a.m, a.n_keys, a.heads, a.head_dim),
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![
                (1, qb.resource()),
                (2, kb.resource()),
                (3, vb.resource()),
                (4, ob.resource()),
                (5, rb.resource()),
            ],
        },
    )
}

/// FLOPs of a dense `m x n_keys` attention (Q K^T and P V, 2 per
/// multiply-add): an upper bound of the launch's work, which visits only
/// the key tiles of each query tile's range union (the ranges live on the
/// device, so the launcher cannot count them; [`visited_flops`] does on the
/// host).
pub fn attention_gqa_flops_upper(m: usize, n_keys: usize, heads: usize, head_dim: usize) -> u64 {
    4 * (m * n_keys * heads * head_dim) as u64
}

/// FLOPs the kernel spends for host `ranges`: per query tile, the key tiles
/// from the lowest `lo` to the highest `hi` of its rows, all `BQ x BK` pairs
/// of each (the padded work a GPU does), Q K^T and P V.
pub fn visited_flops(ranges: &[u32], heads: usize, head_dim: usize) -> u64 {
    let mut keys = 0u64;
    for tile in ranges.chunks(2 * BQ) {
        let rows = tile.chunks_exact(2).filter(|lh| lh[0] < lh[1]);
        let lo = rows.clone().map(|lh| lh[0]).min();
        let hi = rows.map(|lh| lh[1]).max();
        if let (Some(lo), Some(hi)) = (lo, hi) {
            keys += ((hi - lo) as u64).div_ceil(BK as u64) * BK as u64;
        }
    }
    4 * keys * (BQ * heads * head_dim) as u64
}

/// The inputs of [`attention_gqa_cpu`]: host slices of the physical
/// buffers, with the same row maps, columns and sizes as a [`GqaArgs`].
#[derive(Debug, Clone, Copy)]
pub struct GqaCpu<'a> {
    pub q: (&'a [f32], RowMap),
    pub k: (&'a [f32], RowMap),
    pub v: (&'a [f32], RowMap),
    pub cols: Cols,
    pub m: usize,
    pub n_keys: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// `[m, 2]` flat; clamped to `[0, n_keys]` as the kernel does.
    pub ranges: &'a [u32],
    pub scale: f32,
}

/// Plain CPU reference: for every row and head, f64 scores, a two-pass
/// softmax (max, then sum) over the row's key range and the weighted sum of
/// V, rounded once into `out` through `out_rows` from `a.cols.out`. Elements
/// outside those rows and columns are left alone; empty ranges write zeros.
pub fn attention_gqa_cpu(a: &GqaCpu<'_>, out: &mut [f32], out_rows: RowMap) {
    let d = a.head_dim;
    let group = a.heads / a.kv_heads.max(1);
    fn at(op: (&[f32], RowMap), row: usize, col: usize, d: usize) -> &[f32] {
        &op.0[op.1.phys(row) * op.1.ld + col..][..d]
    }
    let mut s = Vec::new();
    for r in 0..a.m {
        let hi = (a.ranges[2 * r + 1] as usize).min(a.n_keys);
        let lo = (a.ranges[2 * r] as usize).min(hi);
        for h in 0..a.heads {
            let g = h / group.max(1);
            let qr = at(a.q, r, a.cols.q + h * d, d);
            s.clear();
            for j in lo..hi {
                let kr = at(a.k, j, a.cols.k + g * d, d);
                let dot: f64 = qr.iter().zip(kr).map(|(&x, &y)| x as f64 * y as f64).sum();
                s.push(dot * a.scale as f64);
            }
            let mx = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut acc = vec![0.0f64; d];
            let mut sum = 0.0f64;
            for (j, &sj) in (lo..hi).zip(&s) {
                let p = (sj - mx).exp();
                sum += p;
                for (o, &x) in acc.iter_mut().zip(at(a.v, j, a.cols.v + g * d, d)) {
                    *o += p * x as f64;
                }
            }
            let o0 = out_rows.phys(r) * out_rows.ld + a.cols.out + h * d;
            for (o, x) in out[o0..o0 + d].iter_mut().zip(&acc) {
                *o = if sum > 0.0 { (x / sum) as f32 } else { 0.0 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn helpers_build_and_check_ranges() {
        assert_eq!(causal_ranges(3), vec![0, 1, 0, 2, 0, 3]);
        assert_eq!(block_ranges(&[2, 1]), vec![0, 2, 0, 2, 2, 3]);
        assert!(check_ranges(&causal_ranges(5), 5, 5).is_ok());
        let e = check_ranges(&[0, 2, 3, 1], 2, 4).unwrap_err().to_string();
        assert!(e.contains("row 1") && e.contains("[3, 1)"), "{e}");
        let e = check_ranges(&[0, 5], 1, 4).unwrap_err().to_string();
        assert!(e.contains("row 0") && e.contains("0..4"), "{e}");
        assert!(check_ranges(&[0, 1], 2, 4).is_err());
    }

    #[test]
    fn visited_flops_skip_outside_the_union() {
        // Two images of 16 rows: each tile visits one 16-key tile.
        let r = block_ranges(&[16, 16]);
        assert_eq!(visited_flops(&r, 1, 4), 2 * 4 * (16 * 16 * 4) as u64);
        // Causal 32: tile 0 visits 1 key tile, tile 1 two.
        let r = causal_ranges(32);
        assert_eq!(visited_flops(&r, 1, 4), 3 * 4 * (16 * 16 * 4) as u64);
    }

    /// Two keys with scores 0 and ln 3 for head 0: weights 1/4 and 3/4; the
    /// second head shares the K/V head (kv_heads = 1); the empty row is 0.
    #[test]
    fn cpu_reference_by_hand() {
        let d = 4;
        // q rows: two heads; k/v rows: one head each.
        let mut qh = vec![0.0f32; 2 * 2 * d];
        qh[0] = 3f32.ln();
        let mut k = vec![0.0f32; 2 * d];
        k[d] = 1.0;
        let v = vec![1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let a = GqaCpu {
            q: (&qh, RowMap::dense(2 * d)),
            k: (&k, RowMap::dense(d)),
            v: (&v, RowMap::dense(d)),
            cols: Cols::default(),
            m: 2,
            n_keys: 2,
            heads: 2,
            kv_heads: 1,
            head_dim: d,
            ranges: &[0, 2, 1, 1],
            scale: 1.0,
        };
        let mut out = vec![9.0f32; 2 * 2 * d];
        attention_gqa_cpu(&a, &mut out, RowMap::dense(2 * d));
        assert!((out[0] - 0.25).abs() < 1e-7 && (out[1] - 0.75).abs() < 1e-7);
        // Head 1 (q = 0): uniform over the two keys.
        assert!((out[4] - 0.5).abs() < 1e-7 && (out[5] - 0.5).abs() < 1e-7);
        assert!(out[8..].iter().all(|&x| x == 0.0));
    }
}
