//! Streams, visibility, segments and the host-built tile lists of one
//! attention call.

use std::collections::BTreeMap;

use crate::error::{Error, Result};

/// Query rows per tile (one workgroup): must match `BQ` in
/// `shaders/attention.wgsl` (4 threads per row of its 64) and the two groups
/// of `R = 8u` rows of `shaders/attention_subgroup.wgsl`.
pub const BQ: usize = 16;
/// Keys per tile: must match `BK` in `shaders/attention.wgsl` (whose score
/// and P V loops spell out 16 keys) and be a multiple of the 8-key chunks of
/// `shaders/attention_subgroup.wgsl`.
pub const BK: usize = 16;
/// u32 fields per query tile in the tile lists: must match `QT` in
/// `shaders/common/attention_io.wgsl`.
pub const QT: usize = 10;
/// u32 fields per key tile in the tile lists: must match `KT` in
/// `shaders/common/attention_io.wgsl`.
pub const KT: usize = 8;
/// Tile-list marker for "no telemetry index" / "no source".
const NONE: u32 = u32::MAX;

/// Telemetry slots per (query tile, head): the most key sources one call
/// tells apart. Must match the per-source arrays (`5u`) of
/// `shaders/attention.wgsl`, `shaders/attention_subgroup.wgsl` and
/// `shaders/common/attention_coop.wgsl`; key tiles of a source at or above it
/// are neither counted, hidden nor injected.
pub const MAX_SOURCES: usize = 5;

/// A key source of one attention call: the telemetry slot its softmax mass
/// is summed into and its bit in the hide and injection masks. What the
/// sources are is the caller's (a model names its own and maps them here).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SourceId(u8);

impl SourceId {
    /// Source `index`; `None` from [`MAX_SOURCES`] on.
    pub const fn new(index: usize) -> Option<SourceId> {
        if index < MAX_SOURCES {
            Some(SourceId(index as u8))
        } else {
            None
        }
    }

    /// Its telemetry slot.
    pub const fn index(self) -> usize {
        self.0 as usize
    }

    /// Its bit in a hide mask or an injection mask.
    pub const fn bit(self) -> u32 {
        1 << self.0
    }
}

/// Rows of one stream of one sample, as keys.
#[derive(Debug, Clone, PartialEq)]
pub struct KeySeg {
    pub name: String,
    pub input: usize,
    /// Element offsets (within the input tensor) of K and V of row 0.
    pub k_base: usize,
    pub v_base: usize,
    /// Elements between consecutive rows.
    pub ld: usize,
    pub rows: usize,
    /// heads * head_dim of the stream.
    pub width: usize,
    /// Telemetry source (None: not counted, hidden nor injected).
    pub source: Option<SourceId>,
    /// Row index of this segment's row 0 in an injected K/V buffer.
    pub inject_row0: usize,
}

/// Rows of one stream of one sample, as queries, with the keys they see.
#[derive(Debug, Clone, PartialEq)]
pub struct QuerySeg {
    pub name: String,
    pub input: usize,
    pub q_base: usize,
    pub q_ld: usize,
    pub rows: usize,
    pub width: usize,
    /// Element offset of row 0 in the output and elements between rows.
    pub o_base: usize,
    pub o_ld: usize,
    pub keys: Vec<KeySeg>,
    pub telemetry: bool,
    /// The call's interventions act on these queries: the hide mask and the
    /// injected K/V apply (and split-KV, where the launch asks for it).
    pub steered: bool,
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
    /// Split segments into tiles; validates every segment against the input
    /// tensors' element counts (`input_len`) and the stream width.
    pub fn build(segs: &[QuerySeg], width: usize, input_len: &[usize; 5]) -> Result<TileList> {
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
                &ctx, "queries", q.input, q.q_base, q.q_ld, q.rows, width, input_len,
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
                    &kctx, "keys", k.input, k.k_base, k.ld, k.rows, width, input_len,
                )?;
                check_extent(
                    &kctx, "values", k.input, k.v_base, k.ld, k.rows, width, input_len,
                )?;
                let mut r0 = 0;
                while r0 < k.rows {
                    let nk = BK.min(k.rows - r0);
                    tl.ktiles.extend_from_slice(&[
                        k.input as u32,
                        u(k.k_base + r0 * k.ld),
                        u(k.v_base + r0 * k.ld),
                        u(k.ld),
                        nk as u32,
                        k.source.map_or(NONE, |s| s.index() as u32),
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
                    q.input as u32,
                    u(q.q_base + r0 * q.q_ld),
                    u(q.q_ld),
                    nq as u32,
                    u(q.o_base + r0 * q.o_ld),
                    u(q.o_ld),
                    kv_begin as u32,
                    kv_end as u32,
                    tel,
                    q.steered as u32,
                ]);
                tl.n_qtiles += 1;
                r0 += nq;
            }
            tl.seg_rows.push(q.rows);
        }
        Ok(tl)
    }

    /// Sum per-(tile, head) telemetry (`[n_tel, heads, MAX_SOURCES]`) into
    /// per-segment totals `[segments][MAX_SOURCES]` (summed over rows and
    /// heads, not normalised).
    pub fn reduce_telemetry(&self, tel: &[f32], heads: usize) -> Vec<[f64; MAX_SOURCES]> {
        let mut out = vec![[0.0f64; MAX_SOURCES]; self.seg_rows.len()];
        for (ti, &seg) in self.tel_segment.iter().enumerate() {
            for h in 0..heads {
                for s in 0..MAX_SOURCES {
                    out[seg][s] += tel[(ti * heads + h) * MAX_SOURCES + s] as f64;
                }
            }
        }
        out
    }

    /// Number of telemetry entries (`tiles * heads * MAX_SOURCES` floats).
    pub fn tel_len(&self, heads: usize) -> usize {
        self.tel_segment.len() * heads * MAX_SOURCES
    }

    /// (query rows, key rows) pairs visited, summed over tiles, counting
    /// whole tiles as the kernel computes them (for FLOP accounting).
    pub fn visited_pairs(&self, hide_mask: u32) -> (u64, u64) {
        let mut exact = 0u64;
        let mut padded = 0u64;
        for t in 0..self.n_qtiles {
            let q = &self.qtiles[t * QT..][..QT];
            let (nq, b, e, steered) = (q[3] as u64, q[6] as usize, q[7] as usize, q[9] & 1 == 1);
            for k in b..e {
                let kt = &self.ktiles[k * KT..][..KT];
                if steered && (kt[5] as usize) < MAX_SOURCES && (hide_mask >> kt[5]) & 1 == 1 {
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
    input: usize,
    base: usize,
    ld: usize,
    rows: usize,
    width: usize,
    input_len: &[usize; 5],
) -> Result<()> {
    if input >= 5 {
        return Err(Error::arg(ctx, "input", format!("input {input} (0..=4)")));
    }
    if rows == 0 {
        return Ok(());
    }
    let need = base + (rows - 1) * ld + width;
    if need > input_len[input] || base + rows * ld > u32::MAX as usize {
        return Err(Error::arg(
            ctx,
            what,
            format!(
                "{rows} rows at element {base} (ld {ld}) need {need} elements; input {input} holds {}",
                input_len[input]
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
    pub input: usize,
    /// Element offsets of Q, K and V of sample 0, row 0 within the input.
    pub q_base: usize,
    pub k_base: usize,
    pub v_base: usize,
    pub ld: usize,
    /// Rows between samples in the input.
    pub sample_rows: usize,
    /// Valid rows per sample (VL lengths vary; other streams are constant).
    pub rows: Vec<usize>,
    pub width: usize,
    /// The source of its key rows.
    pub source: Option<SourceId>,
    /// Sources row by row where they differ within the stream: per sample,
    /// per row (rows past a sample's list take `source`); key rows are split
    /// into runs of equal source.
    pub row_sources: Option<Vec<Vec<SourceId>>>,
    /// Output placement (element offset of sample 0 row 0, row stride) when
    /// this stream is queried.
    pub o_base: usize,
    pub o_ld: usize,
    /// Row of sample 0 row 0 in an injected K/V buffer for this stream.
    pub inject_row0: usize,
    /// Queries read from elsewhere than the keys' input: `(input, element
    /// base of sample 0 row 0, row stride)`, same rows per sample. `None`:
    /// `input`, `q_base`, `ld`.
    pub q_place: Option<(usize, usize, usize)>,
}

/// What one query stream reads.
#[derive(Debug, Clone, Default, PartialEq)]
struct Rule {
    keys: Vec<String>,
    steered: bool,
}

/// Which key streams each query stream reads, and which query streams the
/// call's interventions act on: the caller's table over its own stream names
/// (the kernels know no streams of their own).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Visibility {
    rules: BTreeMap<String, Rule>,
}

impl Visibility {
    /// `query` reads `keys`, in this order (the order of its key tiles);
    /// replaces an earlier entry of `query`.
    pub fn with(self, query: &str, keys: &[&str]) -> Self {
        self.rule(query, keys, false)
    }

    /// As [`Visibility::with`], and `query` is steered: the hide mask, the
    /// injected K/V and the telemetry of a call apply to its tiles
    /// ([`QuerySeg::steered`]).
    pub fn steered(self, query: &str, keys: &[&str]) -> Self {
        self.rule(query, keys, true)
    }

    fn rule(mut self, query: &str, keys: &[&str], steered: bool) -> Self {
        let keys = keys.iter().map(|s| s.to_string()).collect();
        self.rules.insert(query.into(), Rule { keys, steered });
        self
    }

    /// The key streams `query` reads, if it has an entry.
    pub fn keys(&self, query: &str) -> Option<&[String]> {
        self.rules.get(query).map(|r| &r.keys[..])
    }

    /// Whether `query` is steered.
    pub fn is_steered(&self, query: &str) -> bool {
        self.rules.get(query).is_some_and(|r| r.steered)
    }
}

/// Query segments for `queries` (stream names) over `streams`, one per sample,
/// with keys per `vis`. `telemetry` flags the tiles of every query stream
/// (steered or not: telemetry observes, it does not steer).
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
    for (q, rule) in &vis.rules {
        find(q, "query")?;
        for k in &rule.keys {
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
        if let Some(r) = s.row_sources.as_ref().filter(|r| r.len() != batch) {
            return Err(Error::arg(
                format!("attention stream `{}`", s.name),
                "row_sources",
                format!("{} per-sample lists for batch {batch}", r.len()),
            ));
        }
    }
    let mut out = Vec::new();
    for b in 0..batch {
        for &qn in queries {
            let q = find(qn, "queries")?;
            let keys_of = vis.keys(qn).ok_or_else(|| {
                Error::arg(
                    "attention visibility",
                    "query",
                    format!("no visibility entry for `{qn}`"),
                )
            })?;
            let (q_input, q_base, q_ld) = q.q_place.unwrap_or((q.input, q.q_base, q.ld));
            let mut keys = Vec::new();
            for kn in keys_of {
                let k = find(kn, "key")?;
                keys.extend(key_runs(k, b));
            }
            out.push(QuerySeg {
                name: format!("{}[{b}]", q.name),
                input: q_input,
                q_base: q_base + b * q.sample_rows * q_ld,
                q_ld,
                rows: q.rows[b],
                width: q.width,
                o_base: q.o_base + b * q.sample_rows * q.o_ld,
                o_ld: q.o_ld,
                keys,
                telemetry,
                steered: vis.is_steered(qn),
            });
        }
    }
    Ok(out)
}

/// Key segments of stream `k` for sample `b`, split into runs of equal source.
fn key_runs(k: &Stream, b: usize) -> Vec<KeySeg> {
    let base_row = b * k.sample_rows;
    let seg = |r0: usize, rows: usize, source: Option<SourceId>| KeySeg {
        name: format!("{}[{b}]", k.name),
        input: k.input,
        k_base: k.k_base + (base_row + r0) * k.ld,
        v_base: k.v_base + (base_row + r0) * k.ld,
        ld: k.ld,
        rows,
        width: k.width,
        source,
        inject_row0: k.inject_row0 + base_row + r0,
    };
    let n = k.rows[b];
    let Some(rows) = &k.row_sources else {
        return vec![seg(0, n, k.source)];
    };
    let source = |r: usize| rows[b].get(r).copied().or(k.source);
    let mut v = Vec::new();
    let mut r0 = 0;
    while r0 < n {
        let src = source(r0);
        let mut r1 = r0;
        while r1 < n && source(r1) == src {
            r1 += 1;
        }
        v.push(seg(r0, r1 - r0, src));
        r0 = r1;
    }
    v
}
