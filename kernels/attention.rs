//! Fused masked trimodal attention: segmented, block-skipping flash attention
//! with per-source telemetry, interventions and K/V injection.
//!
//! Math (SPEC sections 3, 4 "Joint attention", 8): per head,
//! `O = softmax(Q K^T / sqrt(head_dim)) V` over the keys a query may see.
//! Queries and keys come in *segments*: rows of one stream of one sample,
//! living in one of five buffers (*slots*: fresh fused q/k/v buffers, K/V
//! caches, injected K/V). A query segment lists the key segments it sees
//! ([`Visibility`], SPEC's table by default). The host splits query segments
//! into tiles of [`BQ`] rows and key segments into tiles of at most [`BK`]
//! rows ([`TileList`]); each workgroup runs one (query tile, head) over its
//! key tiles only, so a hidden (query tile, key tile) pair is never loaded.
//!
//! Telemetry: for query segments flagged `telemetry`, the kernel also returns
//! the softmax mass on each [`Source`], summed over the tile's rows, per
//! (tile, head); [`TileList::reduce_telemetry`] sums tiles per segment.
//! SPEC's allocation `R_l^m` is that sum over a sample's action queries and
//! heads divided by `rows * heads`.
//!
//! Interventions act on action query tiles only: a hide mask (bit per
//! source) drops those key tiles; injected sources read their K/V from slot
//! 4 (`[rows, 2, heads*head_dim]` per step) instead of the live buffers.

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Query rows per tile (one workgroup).
pub const BQ: usize = 16;
/// Keys per tile.
pub const BK: usize = 16;
/// u32 fields per query tile / key tile in the tile lists.
pub const QT: usize = 10;
pub const KT: usize = 8;
const NONE: u32 = u32::MAX;

/// Tolerance against [`attention_cpu`]: the online softmax rescales partial
/// sums in a different order than the plain two-pass reference (f64), giving
/// errors of a few f32 ulps of the largest |v| (values here are O(1)).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-4, 2e-5);

/// The key sources of the telemetry, in SPEC order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Source {
    VlText = 0,
    VlImage = 1,
    Condition = 2,
    Future = 3,
    Action = 4,
}

impl Source {
    pub const ALL: [Source; 5] = [
        Source::VlText,
        Source::VlImage,
        Source::Condition,
        Source::Future,
        Source::Action,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Source::VlText => "vl_text",
            Source::VlImage => "vl_image",
            Source::Condition => "condition",
            Source::Future => "future",
            Source::Action => "action",
        }
    }

    pub fn bit(self) -> u32 {
        1 << self as u32
    }

    /// Position in telemetry order.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Rows of one stream of one sample, as keys.
#[derive(Debug, Clone, PartialEq)]
pub struct KeySeg {
    pub name: String,
    pub slot: usize,
    /// Element offsets (within the slot tensor) of K and V of row 0.
    pub k_base: usize,
    pub v_base: usize,
    /// Elements between consecutive rows.
    pub ld: usize,
    pub rows: usize,
    /// heads * head_dim of the stream.
    pub width: usize,
    /// Telemetry source (None: not counted, e.g. text-context keys).
    pub source: Option<Source>,
    /// Row index of this segment's row 0 in an injected K/V buffer.
    pub inject_row0: usize,
}

/// Rows of one stream of one sample, as queries, with the keys they see.
#[derive(Debug, Clone, PartialEq)]
pub struct QuerySeg {
    pub name: String,
    pub slot: usize,
    pub q_base: usize,
    pub q_ld: usize,
    pub rows: usize,
    pub width: usize,
    /// Element offset of row 0 in the output and elements between rows.
    pub o_base: usize,
    pub o_ld: usize,
    pub keys: Vec<KeySeg>,
    pub telemetry: bool,
    /// Action queries: interventions and injection apply.
    pub action: bool,
}

/// Host-built work lists of one attention call.
#[derive(Debug, Clone, Default)]
pub struct TileList {
    pub qtiles: Vec<u32>,
    pub ktiles: Vec<u32>,
    pub n_qtiles: usize,
    /// For each telemetry index, the query segment it belongs to.
    pub tel_segment: Vec<usize>,
    /// Rows of each query segment (to normalise telemetry).
    pub seg_rows: Vec<usize>,
}

impl TileList {
    /// Split segments into tiles; validates every segment against the slot
    /// tensors' element counts (`slot_len`) and the stream width.
    pub fn build(segs: &[QuerySeg], width: usize, slot_len: &[usize; 5]) -> Result<TileList> {
        let mut tl = TileList::default();
        for (si, q) in segs.iter().enumerate() {
            let ctx = format!("attention segment `{}`", q.name);
            if q.width != width {
                return Err(Error::arg(
                    &ctx,
                    "width",
                    format!("{} != heads*head_dim = {width}", q.width),
                ));
            }
            check_extent(
                &ctx, "queries", q.slot, q.q_base, q.q_ld, q.rows, width, slot_len,
            )?;
            let kv_begin = tl.ktiles.len() / KT;
            for k in &q.keys {
                let kctx = format!("attention key segment `{}` (seen by `{}`)", k.name, q.name);
                if k.width != width {
                    return Err(Error::arg(
                        &kctx,
                        "width",
                        format!("{} != heads*head_dim = {width}", k.width),
                    ));
                }
                check_extent(
                    &kctx, "keys", k.slot, k.k_base, k.ld, k.rows, width, slot_len,
                )?;
                check_extent(
                    &kctx, "values", k.slot, k.v_base, k.ld, k.rows, width, slot_len,
                )?;
                let mut r0 = 0;
                while r0 < k.rows {
                    let nk = BK.min(k.rows - r0);
                    tl.ktiles.extend_from_slice(&[
                        k.slot as u32,
                        u(k.k_base + r0 * k.ld),
                        u(k.v_base + r0 * k.ld),
                        u(k.ld),
                        nk as u32,
                        k.source.map_or(NONE, |s| s as u32),
                        u(k.inject_row0 + r0),
                        0,
                    ]);
                    r0 += nk;
                }
            }
            let kv_end = tl.ktiles.len() / KT;
            let mut r0 = 0;
            while r0 < q.rows {
                let nq = BQ.min(q.rows - r0);
                let tel = if q.telemetry {
                    tl.tel_segment.push(si);
                    (tl.tel_segment.len() - 1) as u32
                } else {
                    NONE
                };
                tl.qtiles.extend_from_slice(&[
                    q.slot as u32,
                    u(q.q_base + r0 * q.q_ld),
                    u(q.q_ld),
                    nq as u32,
                    u(q.o_base + r0 * q.o_ld),
                    u(q.o_ld),
                    kv_begin as u32,
                    kv_end as u32,
                    tel,
                    q.action as u32,
                ]);
                tl.n_qtiles += 1;
                r0 += nq;
            }
            tl.seg_rows.push(q.rows);
        }
        Ok(tl)
    }

    /// Sum per-(tile, head) telemetry (`[n_tel, heads, 5]`) into per-segment
    /// totals `[segments][5]` (summed over rows and heads, not normalised).
    pub fn reduce_telemetry(&self, tel: &[f32], heads: usize) -> Vec<[f64; 5]> {
        let mut out = vec![[0.0f64; 5]; self.seg_rows.len()];
        for (ti, &seg) in self.tel_segment.iter().enumerate() {
            for h in 0..heads {
                for s in 0..5 {
                    out[seg][s] += tel[(ti * heads + h) * 5 + s] as f64;
                }
            }
        }
        out
    }

    /// Number of telemetry entries (`tiles * heads * 5` floats).
    pub fn tel_len(&self, heads: usize) -> usize {
        self.tel_segment.len() * heads * 5
    }

    /// (query rows, key rows) pairs visited, summed over tiles, counting
    /// whole tiles as the kernel computes them (for FLOP accounting).
    pub fn visited_pairs(&self, hide_mask: u32) -> (u64, u64) {
        let mut exact = 0u64;
        let mut padded = 0u64;
        for t in 0..self.n_qtiles {
            let q = &self.qtiles[t * QT..][..QT];
            let (nq, b, e, action) = (q[3] as u64, q[6] as usize, q[7] as usize, q[9] & 1 == 1);
            for k in b..e {
                let kt = &self.ktiles[k * KT..][..KT];
                if action && kt[5] < 5 && (hide_mask >> kt[5]) & 1 == 1 {
                    continue;
                }
                exact += nq * kt[4] as u64;
                padded += (BQ * BK) as u64;
            }
        }
        (exact, padded)
    }
}

fn u(v: usize) -> u32 {
    v as u32
}

#[allow(clippy::too_many_arguments)]
fn check_extent(
    ctx: &str,
    what: &str,
    slot: usize,
    base: usize,
    ld: usize,
    rows: usize,
    width: usize,
    slot_len: &[usize; 5],
) -> Result<()> {
    if slot >= 5 {
        return Err(Error::arg(ctx, "slot", format!("slot {slot} (0..=4)")));
    }
    if rows == 0 {
        return Ok(());
    }
    let need = base + (rows - 1) * ld + width;
    if need > slot_len[slot] || base + rows * ld > u32::MAX as usize {
        return Err(Error::arg(
            ctx,
            what,
            format!(
                "{rows} rows at element {base} (ld {ld}) need {need} elements; slot {slot} holds {}",
                slot_len[slot]
            ),
        ));
    }
    if ld < width {
        return Err(Error::arg(
            ctx,
            what,
            format!("row stride {ld} < width {width}"),
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Visibility: which key streams each query stream reads.

/// A stream of the joint attention, laid out the same way for every sample.
#[derive(Debug, Clone)]
pub struct Stream {
    pub name: String,
    pub slot: usize,
    /// Element offsets of Q, K and V of sample 0, row 0 within the slot.
    pub q_base: usize,
    pub k_base: usize,
    pub v_base: usize,
    pub ld: usize,
    /// Rows between samples in the slot.
    pub sample_rows: usize,
    /// Valid rows per sample (VL lengths vary; other streams are constant).
    pub rows: Vec<usize>,
    pub width: usize,
    pub source: Option<Source>,
    /// For the VL stream: per sample, per row, true for image tokens; key rows
    /// are split into runs of equal source (vl_text / vl_image).
    pub image_mask: Option<Vec<Vec<bool>>>,
    /// Output placement (element offset of sample 0 row 0, row stride) when
    /// this stream is queried.
    pub o_base: usize,
    pub o_ld: usize,
    /// Row of sample 0 row 0 in an injected K/V buffer for this stream.
    pub inject_row0: usize,
    /// Queries read from elsewhere than the keys' slot: `(slot, element
    /// base of sample 0 row 0, row stride)`, same rows per sample. `None`:
    /// `slot`, `q_base`, `ld`.
    pub q_place: Option<(usize, usize, usize)>,
}

/// `query stream -> key streams`.
#[derive(Debug, Clone, Default)]
pub struct Visibility(pub BTreeMap<String, Vec<String>>);

impl Visibility {
    /// SPEC's table: action reads all; future reads condition + future;
    /// condition reads condition (`isolated`) or condition + future (`full`);
    /// VL reads VL.
    pub fn spec(full: bool) -> Visibility {
        let mut m = BTreeMap::new();
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        m.insert("action".into(), s(&["condition", "future", "action", "vl"]));
        m.insert("future".into(), s(&["condition", "future"]));
        m.insert(
            "condition".into(),
            if full {
                s(&["condition", "future"])
            } else {
                s(&["condition"])
            },
        );
        m.insert("vl".into(), s(&["vl"]));
        Visibility(m)
    }

    pub fn with(mut self, query: &str, keys: &[&str]) -> Self {
        self.0
            .insert(query.into(), keys.iter().map(|s| s.to_string()).collect());
        self
    }
}

/// Query segments for `queries` (stream names) over `streams`, one per sample,
/// with keys per `vis`. `telemetry` flags the action stream's tiles.
pub fn joint_segments(
    streams: &[Stream],
    queries: &[&str],
    vis: &Visibility,
    batch: usize,
    telemetry: bool,
) -> Result<Vec<QuerySeg>> {
    let find = |name: &str, arg: &str| {
        streams.iter().find(|s| s.name == name).ok_or_else(|| {
            let known: Vec<_> = streams.iter().map(|s| s.name.as_str()).collect();
            Error::arg(
                "attention visibility",
                arg,
                format!("unknown segment `{name}`; known: {known:?}"),
            )
        })
    };
    for (q, ks) in &vis.0 {
        find(q, "query")?;
        for k in ks {
            find(k, "key")?;
        }
    }
    for s in streams {
        if s.rows.len() != batch {
            return Err(Error::arg(
                format!("attention stream `{}`", s.name),
                "rows",
                format!("{} per-sample lengths for batch {batch}", s.rows.len()),
            ));
        }
        if let Some(b) = s.rows.iter().find(|&&r| r > s.sample_rows) {
            return Err(Error::arg(
                format!("attention stream `{}`", s.name),
                "rows",
                format!(
                    "length {b} is longer than its buffer of {} rows per sample",
                    s.sample_rows
                ),
            ));
        }
    }
    let mut out = Vec::new();
    for b in 0..batch {
        for &qn in queries {
            let q = find(qn, "queries")?;
            let keys_of = vis.0.get(qn).ok_or_else(|| {
                Error::arg(
                    "attention visibility",
                    "query",
                    format!("no visibility entry for `{qn}`"),
                )
            })?;
            let (q_slot, q_base, q_ld) = q.q_place.unwrap_or((q.slot, q.q_base, q.ld));
            let mut keys = Vec::new();
            for kn in keys_of {
                let k = find(kn, "key")?;
                keys.extend(key_runs(k, b));
            }
            out.push(QuerySeg {
                name: format!("{}[{b}]", q.name),
                slot: q_slot,
                q_base: q_base + b * q.sample_rows * q_ld,
                q_ld,
                rows: q.rows[b],
                width: q.width,
                o_base: q.o_base + b * q.sample_rows * q.o_ld,
                o_ld: q.o_ld,
                keys,
                telemetry: telemetry && qn == "action",
                action: qn == "action",
            });
        }
    }
    Ok(out)
}

/// Key segments of stream `k` for sample `b`, split into runs of equal source.
fn key_runs(k: &Stream, b: usize) -> Vec<KeySeg> {
    let base_row = b * k.sample_rows;
    let seg = |r0: usize, rows: usize, source: Option<Source>| KeySeg {
        name: format!("{}[{b}]", k.name),
        slot: k.slot,
        k_base: k.k_base + (base_row + r0) * k.ld,
        v_base: k.v_base + (base_row + r0) * k.ld,
        ld: k.ld,
        rows,
        width: k.width,
        source,
        inject_row0: k.inject_row0 + base_row + r0,
    };
    let n = k.rows[b];
    match &k.image_mask {
        None => vec![seg(0, n, k.source)],
        Some(mask) => {
            let mut v = Vec::new();
            let mut r0 = 0;
            while r0 < n {
                let img = mask[b].get(r0).copied().unwrap_or(false);
                let mut r1 = r0;
                while r1 < n && mask[b].get(r1).copied().unwrap_or(false) == img {
                    r1 += 1;
                }
                let src = if img { Source::VlImage } else { Source::VlText };
                v.push(seg(r0, r1 - r0, Some(src)));
                r0 = r1;
            }
            v
        }
    }
}

// ---------------------------------------------------------------------------
// GPU launcher.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    heads: u32,
    n_qtiles: u32,
    scale: f32,
    hide_mask: u32,
    inject_mask: u32,
    inject_base: u32,
    inject_step_stride: u32,
    inject_ld: u32,
    tel_base: u32,
    tel_step_stride: u32,
    slot_off: [u32; 5],
    o_off: u32,
}

impl Params {
    /// The same launch with another set of sources hidden from action queries.
    pub fn with_hide_mask(mut self, mask: u32) -> Params {
        self.hide_mask = mask;
        self
    }
}

/// Injected K/V read by action queries for one source.
#[derive(Debug, Clone, Copy)]
pub struct Inject {
    /// Sources read from slot 4 ([`Source::bit`]s).
    pub sources: u32,
    /// Element base within slot 4 of the K of row 0 (V follows K at
    /// `heads * head_dim`), elements between steps, elements per row.
    pub base: usize,
    pub step_stride: usize,
    pub ld: usize,
}

/// Telemetry output placement.
#[derive(Debug, Clone, Copy)]
pub struct TelemetryOut<'a> {
    pub buffer: &'a Tensor,
    pub base: usize,
    pub step_stride: usize,
}

/// Which kernel runs the attention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AttentionStrategy {
    /// `Subgroup` on software adapters that have subgroups, else `Tiled`.
    #[default]
    Auto,
    /// `attention.wgsl`: 64 threads, K/V tiles staged in workgroup memory.
    Tiled,
    /// `attention_subgroup.wgsl`: one 8-lane subgroup, register broadcasts
    /// (head_dim % 32 == 0).
    Subgroup,
}

/// The strategy `Auto` resolves to on this adapter for this head dim.
/// `EWAM_ATTENTION=tiled` (or `subgroup`) overrides the per-adapter choice,
/// to turn a fast path off on a driver that misbehaves or to compare them.
pub fn auto_strategy(gpu: &dyn Gpu, head_dim: usize) -> AttentionStrategy {
    match crate::gpu::env_override("EWAM_ATTENTION") {
        Some("tiled") => return AttentionStrategy::Tiled,
        Some("subgroup") if head_dim % 32 == 0 && crate::gemm::subgroup_available(gpu) => {
            return AttentionStrategy::Subgroup
        }
        _ => {}
    }
    if gpu.adapter_info().device_type == wgpu::DeviceType::Cpu
        && crate::gemm::subgroup_available(gpu)
        && head_dim % 32 == 0
    {
        AttentionStrategy::Subgroup
    } else {
        AttentionStrategy::Tiled
    }
}

/// Everything an attention launch needs. Slot 4 is the injection slot.
#[derive(Debug, Clone)]
pub struct AttentionArgs<'a> {
    pub label: &'a str,
    pub heads: usize,
    pub head_dim: usize,
    pub slots: [Option<&'a Tensor>; 5],
    pub out: &'a Tensor,
    pub qtiles: &'a Tensor,
    pub ktiles: &'a Tensor,
    /// Query tiles to dispatch (the list may hold fewer; extra workgroups
    /// see `nq = 0` and exit).
    pub n_qtiles: usize,
    pub telemetry: Option<TelemetryOut<'a>>,
    /// u32 `[1]` holding the current step (telemetry and injection offsets).
    pub step: Option<&'a Tensor>,
    pub hide_mask: u32,
    pub inject: Option<Inject>,
    /// K/V slots hold packed f16 (Q rows must then live in an f32 slot).
    pub kv_f16: bool,
    pub strategy: AttentionStrategy,
}

impl<'a> AttentionArgs<'a> {
    /// A launch without telemetry, interventions or injection, f32 K/V, the
    /// adapter's kernel; set the other fields with struct update syntax.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        label: &'a str,
        heads: usize,
        head_dim: usize,
        slots: [Option<&'a Tensor>; 5],
        out: &'a Tensor,
        qtiles: &'a Tensor,
        ktiles: &'a Tensor,
        n_qtiles: usize,
    ) -> Self {
        AttentionArgs {
            label,
            heads,
            head_dim,
            slots,
            out,
            qtiles,
            ktiles,
            n_qtiles,
            telemetry: None,
            step: None,
            hide_mask: 0,
            inject: None,
            kv_f16: false,
            strategy: AttentionStrategy::Auto,
        }
    }
}

/// The parameter block for `a` (rewrite it per call with
/// [`Dispatch::rewrite_params`] when the hide mask or injection change).
pub fn attention_params(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> Result<Params> {
    let k = format!("attention `{}`", a.label);
    let mut slot_off = [0u32; 5];
    for (i, s) in a.slots.iter().enumerate() {
        if let Some(t) = s {
            slot_off[i] = bind_storage(gpu, &k, &format!("slot {i}"), t)?.elem_offset;
        }
    }
    let o_off = bind_storage(gpu, &k, "out", a.out)?.elem_offset;
    let (tel_base, tel_step_stride) = match &a.telemetry {
        Some(t) => (
            bind_storage(gpu, &k, "telemetry", t.buffer)?.elem_offset as usize + t.base,
            t.step_stride,
        ),
        None => (0, 0),
    };
    Ok(Params {
        heads: a.heads as u32,
        n_qtiles: a.n_qtiles as u32,
        scale: 1.0 / (a.head_dim as f32).sqrt(),
        hide_mask: a.hide_mask,
        inject_mask: a.inject.map_or(0, |i| i.sources),
        inject_base: a.inject.map_or(0, |i| i.base as u32),
        inject_step_stride: a.inject.map_or(0, |i| i.step_stride as u32),
        inject_ld: a.inject.map_or(0, |i| i.ld as u32),
        tel_base: tel_base as u32,
        tel_step_stride: tel_step_stride as u32,
        slot_off,
        o_off,
    })
}

/// Validate and build the attention dispatch (grid: query tiles x heads).
pub fn attention_gpu(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> Result<Dispatch> {
    let k = format!("attention `{}`", a.label);
    let d = a.head_dim;
    if !matches!(d, 8..=128) || d % 8 != 0 {
        return Err(Error::arg(
            &k,
            "head_dim",
            format!("{d} (multiple of 8, at most 128)"),
        ));
    }
    if a.heads == 0 {
        return Err(Error::arg(&k, "heads", "must be > 0"));
    }
    let unit = if a.kv_f16 { 8 } else { 4 };
    for (i, s) in a.slots.iter().enumerate() {
        if let Some(t) = s {
            let want: &[Dtype] = if a.kv_f16 && i != 4 {
                &[Dtype::F16, Dtype::F32]
            } else {
                &[Dtype::F32]
            };
            t.expect_dtype(&k, &format!("slot {i}"), want)?;
            let off = bind_storage(gpu, &k, &format!("slot {i}"), t)?.elem_offset as usize;
            let u = if t.dtype == Dtype::F16 { unit } else { 4 };
            if off % u != 0 {
                return Err(Error::arg(
                    &k,
                    format!("slot {i}"),
                    format!("element offset {off} not a multiple of {u}"),
                ));
            }
        }
    }
    a.out.expect_dtype(&k, "out", &[Dtype::F32])?;
    a.qtiles.expect_dtype(&k, "qtiles", &[Dtype::U32])?;
    a.ktiles.expect_dtype(&k, "ktiles", &[Dtype::U32])?;
    a.qtiles.expect_len(&k, "qtiles", a.n_qtiles * QT)?;
    if a.inject.is_some() && a.slots[4].is_none() {
        return Err(Error::arg(&k, "inject", "injection needs slot 4 bound"));
    }
    if (a.telemetry.is_some() || a.inject.is_some()) && a.step.is_none() {
        return Err(Error::arg(
            &k,
            "step",
            "telemetry and injection need the step buffer",
        ));
    }
    let limits = gpu.limits();
    if limits.max_storage_buffers_per_shader_stage < 10 {
        return Err(Error::Limit {
            kernel: k,
            argument: "bindings".into(),
            limit: "max_storage_buffers_per_shader_stage",
            value: 10,
            max: limits.max_storage_buffers_per_shader_stage as u64,
        });
    }
    let params = attention_params(gpu, a)?;
    let dummy = gpu.dummy();
    let mut bound = Vec::new();
    for (i, s) in a.slots.iter().enumerate() {
        bound.push(
            s.map(|t| bind_storage(gpu, &k, &format!("slot {i}"), t))
                .transpose()?,
        );
    }
    let ob = bind_storage(gpu, &k, "out", a.out)?;
    let qb = bind_storage(gpu, &k, "qtiles", a.qtiles)?;
    let kb = bind_storage(gpu, &k, "ktiles", a.ktiles)?;
    let tb = a
        .telemetry
        .as_ref()
        .map(|t| bind_storage(gpu, &k, "telemetry", t.buffer))
        .transpose()?;
    let sb = a
        .step
        .map(|t| bind_storage(gpu, &k, "step", t))
        .transpose()?;
    if qb.elem_offset != 0 || kb.elem_offset != 0 || sb.as_ref().is_some_and(|b| b.elem_offset != 0)
    {
        return Err(Error::arg(
            &k,
            "qtiles/ktiles/step",
            "must start at an aligned offset",
        ));
    }
    let mut bindings: Vec<(u32, wgpu::BindingResource)> = Vec::new();
    for (i, b) in bound.iter().enumerate() {
        bindings.push((
            1 + i as u32,
            b.as_ref()
                .map_or_else(|| dummy.as_entire_binding(), |b| b.resource()),
        ));
    }
    bindings.push((6, ob.resource()));
    bindings.push((7, qb.resource()));
    bindings.push((8, kb.resource()));
    bindings.push((
        9,
        tb.as_ref()
            .map_or_else(|| gpu.dummy_rw().as_entire_binding(), |b| b.resource()),
    ));
    bindings.push((
        10,
        sb.as_ref()
            .map_or_else(|| dummy.as_entire_binding(), |b| b.resource()),
    ));
    let strategy = match a.strategy {
        AttentionStrategy::Auto => auto_strategy(gpu, d),
        s => s,
    };
    let key = match strategy {
        AttentionStrategy::Subgroup => {
            if d % 32 != 0 {
                return Err(Error::arg(
                    &k,
                    "strategy",
                    format!("the subgroup kernel needs head_dim % 32 == 0, not {d}"),
                ));
            }
            if !crate::gemm::subgroup_available(gpu) {
                return Err(Error::MissingFeature {
                    kernel: k,
                    feature: "subgroups (at least 8 lanes)",
                    adapter: gpu.adapter_info().name.clone(),
                });
            }
            PipelineKey::new(&shaders::ATTENTION_SUBGROUP, "attention_subgroup")
        }
        _ => PipelineKey::new(&shaders::ATTENTION, "attention"),
    };
    let key = key
        .with("D", d as u32)
        .with("KV_F16", if a.kv_f16 { 1.0 } else { 0.0 })
        .with("TELEMETRY", if a.telemetry.is_some() { 1.0 } else { 0.0 });
    let label = format!("attention:{}", a.label);
    gpu::build(
        gpu,
        Launch {
            label: label.clone(),
            family: Family::Attention,
            key,
            workgroups: [a.n_qtiles.max(1) as u32, a.heads as u32, 1],
            flops: 0,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, &label, &params)),
            bindings,
        },
    )
}

/// FLOPs of the visited tiles (`4 * pairs * head_dim * heads`: QK^T and PV).
pub fn attention_flops(pairs: u64, heads: usize, head_dim: usize) -> u64 {
    4 * pairs * (heads * head_dim) as u64
}

// ---------------------------------------------------------------------------
// CPU reference.

/// Plain reference: scores and softmax materialised per (query row, head)
/// over the visible keys, in f64. Applies the same hide mask and injection to
/// action segments. `slots` are f32 views of the slot tensors (f16 already
/// decoded); `inject` reads slot 4 at `base + step * step_stride + row * ld`.
/// Writes `out` and returns per-segment telemetry sums `[segments][5]`.
#[allow(clippy::too_many_arguments)]
pub fn attention_cpu(
    slots: [&[f32]; 5],
    segs: &[QuerySeg],
    heads: usize,
    head_dim: usize,
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    out: &mut [f32],
) -> Vec<[f64; 5]> {
    let scale = 1.0 / (head_dim as f64).sqrt();
    let width = heads * head_dim;
    let mut tel = vec![[0.0f64; 5]; segs.len()];
    for (si, q) in segs.iter().enumerate() {
        // Gather the visible keys: (slot, k offset, v offset, source).
        let mut keys: Vec<(usize, usize, usize, Option<Source>)> = Vec::new();
        for k in &q.keys {
            if q.action && k.source.is_some_and(|s| hide_mask & s.bit() != 0) {
                continue;
            }
            for j in 0..k.rows {
                match inject {
                    Some(inj)
                        if q.action && k.source.is_some_and(|s| inj.sources & s.bit() != 0) =>
                    {
                        let b = inj.base + step * inj.step_stride + (k.inject_row0 + j) * inj.ld;
                        keys.push((4, b, b + width, k.source));
                    }
                    _ => keys.push((k.slot, k.k_base + j * k.ld, k.v_base + j * k.ld, k.source)),
                }
            }
        }
        for r in 0..q.rows {
            let qrow = &slots[q.slot][q.q_base + r * q.q_ld..];
            for h in 0..heads {
                let qh = &qrow[h * head_dim..][..head_dim];
                let scores: Vec<f64> = keys
                    .iter()
                    .map(|&(s, kb, _, _)| {
                        let kh = &slots[s][kb + h * head_dim..][..head_dim];
                        qh.iter()
                            .zip(kh)
                            .map(|(&a, &b)| a as f64 * b as f64)
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                let z: f64 = e.iter().sum();
                let o = &mut out[q.o_base + r * q.o_ld + h * head_dim..][..head_dim];
                for d in 0..head_dim {
                    let mut acc = 0.0f64;
                    for (ki, &(s, _, vb, _)) in keys.iter().enumerate() {
                        acc += e[ki] * slots[s][vb + h * head_dim + d] as f64;
                    }
                    o[d] = if z > 0.0 { (acc / z) as f32 } else { 0.0 };
                }
                if q.telemetry && z > 0.0 {
                    for (ki, &(_, _, _, src)) in keys.iter().enumerate() {
                        if let Some(s) = src {
                            tel[si][s as usize] += e[ki] / z;
                        }
                    }
                }
            }
        }
    }
    tel
}
