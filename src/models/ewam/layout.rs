//! Row counts of a plan and the one owner of the joint-attention layout.
//!
//! Every step, the video rows (future, plus condition in `full` mode and
//! under the bidirectional mask), the action rows and (bidirectional) the VL
//! rows write their Q, K and V side by side into one fused buffer per stream
//! (`[rows, 3 HD]`: Q at column 0, K at HD, V at 2 HD); the call-constant
//! streams (asymmetric mask: VL, the isolated condition frame; always the
//! text context) keep K and V side by side in per-layer caches (`[rows, 2 HD]`). [`JointLayout`]
//! derives from that one description the projection row maps, the attention
//! input bindings and their streams, the output placement, the tile-list
//! capacities and the K/V capture layout.

use ewam_kernels::attention::{joint_segments, Stream, TileList, Visibility, BK, BQ};
use ewam_kernels::Result;
use ewam_kernels::RowMap;

use super::visibility::{self, vl_row_sources, KvSource, Mask, Query, Source};
use crate::models::ewam::Config;

/// What a plan is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PlanShape {
    pub batch: usize,
    /// Rows per sample of `vl.hidden` (the longest VL sequence).
    pub vl_tokens: usize,
    /// Rows per sample of `text.context` (0 without cross-attention).
    pub text_len: usize,
    /// Most flow steps a call may ask for.
    pub max_steps: usize,
}

/// Rows and sizes of one plan.
#[derive(Debug, Clone, Copy)]
pub struct Geom {
    /// Samples per call.
    pub b: usize,
    /// VL rows per sample (the longest VL sequence; shorter ones are padded).
    pub n: usize,
    /// Text-context rows per sample (0 without cross-attention).
    pub lt: usize,
    /// Attention width: heads x head_dim.
    pub hd: usize,
    /// Condition tokens per sample.
    pub tc: usize,
    /// Future tokens per sample.
    pub tf: usize,
    /// Video rows per sample run every step: tf (isolated) or tc + tf (full,
    /// bidirectional).
    pub tv: usize,
    /// First future row within a sample's per-step video rows.
    pub f0: usize,
    /// Action tokens per sample: state, chunk, registers.
    pub ta: usize,
    /// Action chunk rows per sample.
    pub chunk: usize,
    /// Condition frame in the joint attention every step (`full`, or the
    /// bidirectional mask).
    pub full: bool,
    /// VL rows in the joint attention every step (the bidirectional mask).
    pub vl_per_step: bool,
    /// The visibility table.
    pub mask: Mask,
    /// Timestep rows of the time-embedding tables: `1 + max_steps`.
    pub timestep_rows: usize,
}

impl Geom {
    pub fn new(cfg: &Config, s: &PlanShape) -> Geom {
        let full = cfg.condition_per_step();
        let (tc, tf) = (cfg.cond_tokens(), cfg.future_tokens());
        Geom {
            b: s.batch,
            n: s.vl_tokens,
            lt: s.text_len,
            hd: cfg.hd(),
            tc,
            tf,
            tv: if full { tc + tf } else { tf },
            f0: if full { tc } else { 0 },
            ta: cfg.action_tokens(),
            chunk: cfg.action.chunk,
            full,
            vl_per_step: cfg.bidirectional(),
            mask: Mask::of(cfg),
            timestep_rows: 1 + s.max_steps,
        }
    }
}

/// Attention tile-list capacities (query tiles, key tiles).
#[derive(Debug, Clone, Copy)]
pub struct TileCaps {
    pub q: usize,
    pub k: usize,
}

/// Where one stream's K/V lives, for capture and injection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KvLayout {
    /// Recomputed every step (fresh fused rows) or call-constant (a cache).
    pub per_step: bool,
    /// Which fused buffer holds it when per step.
    pub fused: Option<Fused>,
    pub rows: usize,
    pub ld: usize,
    pub k_offset: usize,
}

/// The per-step fused Q/K/V buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fused {
    Video,
    Action,
    /// The VL rows (bidirectional mask).
    Vl,
}

/// Attention input bindings of the joint attention.
pub mod input {
    /// Fresh video rows `[B tv, 3 HD]`.
    pub const VIDEO: usize = 0;
    /// Fresh action rows `[B ta, 3 HD]`.
    pub const ACTION: usize = 1;
    /// The isolated condition frame's cache of this layer `[B tc, 2 HD]`.
    pub const CONDITION: usize = 2;
    /// The VL cache of this layer `[B n, 2 HD]`, or (bidirectional) the
    /// fresh VL rows `[B n, 3 HD]`.
    pub const VL: usize = 3;
    /// Injected K/V.
    pub const INJECT: usize = 4;
}

/// The joint-attention layout of a plan.
#[derive(Debug, Clone, Copy)]
pub struct JointLayout {
    pub g: Geom,
}

impl JointLayout {
    pub fn new(g: Geom) -> JointLayout {
        JointLayout { g }
    }

    /// Row map of the fused Q/K/V rows (`ld` 3 HD).
    pub fn fused_rows(&self) -> RowMap {
        RowMap::dense(3 * self.g.hd)
    }
    /// Row map of cache rows (K then V, `ld` 2 HD).
    pub fn cache_rows(&self) -> RowMap {
        RowMap::dense(2 * self.g.hd)
    }
    /// Columns of Q, K and V in a fused row.
    pub fn fused_cols(&self) -> [usize; 3] {
        [0, self.g.hd, 2 * self.g.hd]
    }
    /// Columns of K and V in a cache row.
    pub fn cache_cols(&self) -> [usize; 2] {
        [0, self.g.hd]
    }
    /// Per-step video and action rows.
    pub fn video_rows(&self) -> usize {
        self.g.b * self.g.tv
    }
    pub fn action_rows(&self) -> usize {
        self.g.b * self.g.ta
    }
    /// VL rows of the per-step joint attention (bidirectional), else 0.
    pub fn vl_step_rows(&self) -> usize {
        if self.g.vl_per_step {
            self.g.b * self.g.n
        } else {
            0
        }
    }
    /// Rows of the joint attention's output: video rows, action rows, then
    /// (bidirectional) VL rows (at least the isolated condition pass's rows,
    /// which reuse it).
    pub fn out_rows(&self) -> usize {
        self.video_rows().max(self.g.b * self.g.tc) + self.action_rows() + self.vl_step_rows()
    }
    /// First element of the action rows in the output.
    pub fn action_out_offset(&self) -> usize {
        self.video_rows() * self.g.hd
    }
    /// First element of the (bidirectional) VL rows in the output.
    pub fn vl_out_offset(&self) -> usize {
        (self.video_rows().max(self.g.b * self.g.tc) + self.action_rows()) * self.g.hd
    }
    /// The query streams of the per-step joint attention.
    pub fn step_queries(&self) -> Vec<Query> {
        let mut q = Vec::new();
        if self.g.full {
            q.push(Query::Condition);
        }
        q.extend([Query::Future, Query::Action]);
        if self.g.vl_per_step {
            q.push(Query::Vl);
        }
        q
    }

    /// Element counts of the joint attention's five inputs (what tile lists
    /// are validated against).
    pub fn input_lens(&self) -> [usize; 5] {
        let g = &self.g;
        let cond = if g.full { 0 } else { g.b * g.tc * 2 * g.hd };
        let vl_ld = if g.vl_per_step { 3 } else { 2 };
        [
            self.video_rows() * 3 * g.hd,
            self.action_rows() * 3 * g.hd,
            cond,
            g.b * g.n * vl_ld * g.hd,
            0,
        ]
    }
    /// Of the VL stream's own attention (queries `[B n, HD]` in input 0).
    pub fn vl_input_lens(&self) -> [usize; 5] {
        let g = &self.g;
        [g.b * g.n * g.hd, 0, 0, g.b * g.n * 2 * g.hd, 0]
    }
    /// Of the isolated condition pass (queries `[B tc, HD]` in input 0).
    pub fn cond_input_lens(&self) -> [usize; 5] {
        let g = &self.g;
        [g.b * g.tc * g.hd, 0, g.b * g.tc * 2 * g.hd, 0, 0]
    }
    /// Of the cross-attention (queries in input 0, text cache in input 1).
    pub fn cross_input_lens(&self) -> [usize; 5] {
        let g = &self.g;
        let q_rows = self.video_rows().max(g.b * g.tc);
        [q_rows * g.hd, g.b * g.lt * 2 * g.hd, 0, 0, 0]
    }

    /// Tile capacities of the joint attention: per sample, query segments
    /// future + action (+ condition in full mode and bidirectional, + VL
    /// bidirectional), each listing its key tiles; VL keys may split into
    /// up to N runs.
    pub fn joint_caps(&self) -> TileCaps {
        let g = &self.g;
        let q = |r: usize| r.div_ceil(BQ);
        let k = |r: usize| r.div_ceil(BK);
        let per_seg = k(g.tc) + k(g.tf) + k(g.ta) + g.n;
        let rows = |query: &Query| match query {
            Query::Condition => q(g.tc),
            Query::Future => q(g.tf),
            Query::Action => q(g.ta),
            Query::Vl => q(g.n),
        };
        let queries = self.step_queries();
        TileCaps {
            q: g.b * queries.iter().map(rows).sum::<usize>(),
            k: g.b * queries.len() * per_seg,
        }
    }
    pub fn vl_caps(&self) -> TileCaps {
        let g = &self.g;
        TileCaps {
            q: g.b * g.n.div_ceil(BQ),
            k: g.b * g.n,
        }
    }
    pub fn cond_caps(&self) -> TileCaps {
        let g = &self.g;
        TileCaps {
            q: g.b * g.tc.div_ceil(BQ),
            k: g.b * g.tc.div_ceil(BK),
        }
    }
    /// Of the cross-attention for `rows` query rows per sample.
    pub fn cross_caps(&self, rows: usize) -> TileCaps {
        let g = &self.g;
        TileCaps {
            q: g.b * rows.div_ceil(BQ),
            k: g.b * g.lt.div_ceil(BK),
        }
    }
    /// Telemetry slots per (step, layer) of the joint attention: every
    /// query tile it may have (the VL rows' tiles vary with the lengths).
    pub fn telemetry_tiles(&self) -> usize {
        self.joint_caps().q
    }

    /// The streams of the joint attention for these VL lengths and image masks.
    pub fn streams(&self, vl_lengths: &[usize], image_mask: &[Vec<bool>]) -> Vec<Stream> {
        let g = &self.g;
        let hd = g.hd;
        let q = Query::name;
        // Fused rows hold Q, K, V side by side from row `base`; caches K, V
        // (their queries, when queried, come from input 0).
        let stream = |name: &str,
                      input: usize,
                      fused: Option<usize>,
                      rows: Vec<usize>,
                      sample_rows: usize,
                      source: Source| {
            let (q_base, k_base, v_base, ld, q_place) = match fused {
                Some(base) => (
                    base * 3 * hd,
                    base * 3 * hd + hd,
                    base * 3 * hd + 2 * hd,
                    3 * hd,
                    None,
                ),
                None => (0, 0, hd, 2 * hd, Some((0, 0, hd))),
            };
            Stream {
                name: name.into(),
                input,
                q_base,
                k_base,
                v_base,
                ld,
                sample_rows,
                rows,
                width: hd,
                source: Some(source.id()),
                row_sources: None,
                o_base: 0,
                o_ld: hd,
                inject_row0: 0,
                q_place,
            }
        };
        let fused = |name: &str,
                     input: usize,
                     base: usize,
                     rows: usize,
                     sample_rows: usize,
                     source: Source| {
            stream(
                name,
                input,
                Some(base),
                vec![rows; g.b],
                sample_rows,
                source,
            )
        };
        let cached =
            |name: &str, input: usize, rows: Vec<usize>, sample_rows: usize, source: Source| {
                stream(name, input, None, rows, sample_rows, source)
            };
        let future = Stream {
            o_base: g.f0 * hd,
            // Injected K/V mirror the live video rows: future rows start at f0.
            inject_row0: g.f0,
            ..fused(
                q(Query::Future),
                input::VIDEO,
                g.f0,
                g.tf,
                g.tv,
                Source::Future,
            )
        };
        let action = Stream {
            o_base: self.action_out_offset(),
            ..fused(
                q(Query::Action),
                input::ACTION,
                0,
                g.ta,
                g.ta,
                Source::Action,
            )
        };
        let vl_rows = if g.vl_per_step {
            // Fresh fused rows, queried in the joint attention.
            let s = stream(
                q(Query::Vl),
                input::VL,
                Some(0),
                vl_lengths.to_vec(),
                g.n,
                Source::VlText,
            );
            Stream {
                o_base: self.vl_out_offset(),
                ..s
            }
        } else {
            cached(
                q(Query::Vl),
                input::VL,
                vl_lengths.to_vec(),
                g.n,
                Source::VlText,
            )
        };
        let vl = Stream {
            row_sources: Some(vl_row_sources(image_mask)),
            ..vl_rows
        };
        let condition = if g.full {
            fused(
                q(Query::Condition),
                input::VIDEO,
                0,
                g.tc,
                g.tv,
                Source::Condition,
            )
        } else {
            cached(
                q(Query::Condition),
                input::CONDITION,
                vec![g.tc; g.b],
                g.tc,
                Source::Condition,
            )
        };
        vec![future, action, vl, condition]
    }

    /// Query streams of the per-step joint attention and the visibility table.
    pub fn queries(&self) -> (Vec<&'static str>, Visibility) {
        let names = self.step_queries().into_iter().map(Query::name).collect();
        (names, visibility::table(self.g.mask))
    }

    /// Streams of the cross-attention: `rows` video query rows per sample in
    /// input 0, all text-context keys in input 1 (the text cache).
    pub fn cross_streams(&self, rows: usize) -> Vec<Stream> {
        let g = &self.g;
        let hd = g.hd;
        let s = |name: &str, input: usize, v_base: usize, ld: usize, rows: usize| Stream {
            name: name.into(),
            input,
            q_base: 0,
            k_base: 0,
            v_base,
            ld,
            sample_rows: rows,
            rows: vec![rows; g.b],
            width: hd,
            source: None,
            row_sources: None,
            o_base: 0,
            o_ld: hd,
            inject_row0: 0,
            q_place: None,
        };
        vec![s("video", 0, 0, hd, rows), s("text", 1, hd, 2 * hd, g.lt)]
    }

    /// Every tile list of a call on these VL lengths and image masks.
    pub fn tile_lists(&self, vl_lengths: &[usize], masks: &[Vec<bool>]) -> Result<CallTiles> {
        let g = &self.g;
        let streams = self.streams(vl_lengths, masks);
        let (queries, vis) = self.queries();
        let joint = TileList::build(
            &joint_segments(&streams, &queries, &vis, g.b, true)?,
            g.hd,
            &self.input_lens(),
        )?;
        // The once-per-call passes carry telemetry too (their query
        // streams' rows of `attention.allocation_queries`).
        let vl = if g.vl_per_step {
            None
        } else {
            Some(TileList::build(
                &joint_segments(&streams, &[Query::Vl.name()], &vis, g.b, true)?,
                g.hd,
                &self.vl_input_lens(),
            )?)
        };
        let cond = if g.full {
            None
        } else {
            // Isolated: `vis` is the isolated table.
            let cond = [Query::Condition.name()];
            Some(TileList::build(
                &joint_segments(&streams, &cond, &vis, g.b, true)?,
                g.hd,
                &self.cond_input_lens(),
            )?)
        };
        let cross_of = |rows: usize| -> Result<TileList> {
            let s = self.cross_streams(rows);
            let v = Visibility::default().with("video", &["text"]);
            TileList::build(
                &joint_segments(&s, &["video"], &v, g.b, false)?,
                g.hd,
                &self.cross_input_lens(),
            )
        };
        let cross = (g.lt > 0).then(|| cross_of(g.tv)).transpose()?;
        let cross_cond = (g.lt > 0 && !g.full).then(|| cross_of(g.tc)).transpose()?;
        Ok(CallTiles {
            joint,
            vl,
            cond,
            cross,
            cross_cond,
        })
    }

    /// Where `src`'s K/V live.
    pub fn kv(&self, src: KvSource) -> KvLayout {
        let g = &self.g;
        let hd = g.hd;
        let fused = |f: Fused, rows: usize| KvLayout {
            per_step: true,
            fused: Some(f),
            rows,
            ld: 3 * hd,
            k_offset: hd,
        };
        let cached = |rows: usize| KvLayout {
            per_step: false,
            fused: None,
            rows,
            ld: 2 * hd,
            k_offset: 0,
        };
        match src {
            KvSource::Future => fused(Fused::Video, self.video_rows()),
            KvSource::Condition if g.full => fused(Fused::Video, self.video_rows()),
            KvSource::Condition => cached(g.b * g.tc),
            KvSource::Action => fused(Fused::Action, self.action_rows()),
            KvSource::Vl if g.vl_per_step => fused(Fused::Vl, g.b * g.n),
            KvSource::Vl => cached(g.b * g.n),
        }
    }
}

/// The attention tile lists of one call.
pub struct CallTiles {
    pub joint: TileList,
    /// The VL stream's own pass (asymmetric mask).
    pub vl: Option<TileList>,
    pub cond: Option<TileList>,
    pub cross: Option<TileList>,
    pub cross_cond: Option<TileList>,
}
