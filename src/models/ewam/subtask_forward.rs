//! The subtask decoder (SPEC section 12) recorded into the policy call's
//! tail, in the order and with the names of the CPU reference
//! ([`super::subtask`]): the memory from the last step's action stream and
//! the VL stream's final state, its cross-attention K/V once, then every
//! greedy token: embedding gather, the layers (causal self-attention over a
//! K/V cache that grows by one row per token, cross-attention to the memory,
//! SwiGLU), the tied output head, argmax and the stop rule. Every token of
//! every sample is in the same submission as the flow steps; a sample that
//! ended keeps decoding on the GPU and the stop rule masks its ids.
//!
//! Rows: sample `b`'s memory is rows `b M .. b M + M` of `[B M, D]` with
//! `M = action tokens + VL tokens` (padded VL rows are never keys: the
//! per-call key ranges stop at its valid tokens); its cached token `j` is
//! row `b T + j` of a layer's cache `[B T, 2 kw]` (K then V).

use ewam_kernels::greedy;
use ewam_kernels::head_rope::rope_half_table;
use ewam_kernels::{Dtype, Result, RowMap};

use super::config::SubtaskConfig;
use super::forward::Fwd;
use super::layout::Geom;
use super::weights::{DecoderAttention, DecoderLayer, Linear, SubtaskWeights};
use crate::graph::ops_vl::{AttentionGqa, HeadNormRope};
use crate::graph::{linear, Argmax, Gather, Graph, GreedyStep, Norm, Swiglu, Val, HERE};

/// The decoder's buffers.
#[derive(Debug, Clone)]
pub struct SubtaskBufs {
    /// u32 `[B, 2]`: each sample's memory rows `(b M, b M + na + n_valid)`, per call.
    pub mem_ranges: Val,
    /// u32 `[T, B, 2]`: token j's causal key rows `(b T, b T + j + 1)`.
    pub self_ranges: Val,
    /// `[T, B, head_dim / 2, 2]`: rotate-half (cos, sin) of position j.
    pub rope: Val,
    /// u32 `[B]`: the start token; `[B]` each token's argmax; `[n_end]` the end ids.
    pub start: Val,
    pub ids: Val,
    pub ends: Val,
    /// u32 `[B (T + 2)]`: tokens `[B, T]`, lengths `[B]`, done flags `[B]`
    /// ([`greedy`]).
    pub state: Val,
    /// Memory rows per sample.
    pub m: usize,
}

impl SubtaskBufs {
    pub fn declare(g: &mut Graph, c: &SubtaskConfig, ge: &Geom) -> SubtaskBufs {
        let (b, t, hd) = (ge.b, c.max_tokens, c.head_dim);
        let ranges: Vec<u32> = (0..t)
            .flat_map(|j| (0..b).flat_map(move |s| [(s * t) as u32, (s * t + j + 1) as u32]))
            .collect();
        let positions: Vec<u32> = (0..t)
            .flat_map(|j| std::iter::repeat_n(j as u32, b))
            .collect();
        SubtaskBufs {
            mem_ranges: g.persistent("subtask.mem_ranges", &[b, 2], Dtype::U32),
            self_ranges: g.constant_u32("subtask.self_ranges", &[t, b, 2], ranges),
            rope: g.constant_f32(
                "subtask.rope",
                &[t * b, hd / 2, 2],
                rope_half_table(&positions, hd, c.rope_theta),
            ),
            start: g.constant_u32("subtask.start", &[b], vec![c.start_token; b]),
            ids: g.persistent("subtask.ids", &[b], Dtype::U32),
            ends: g.constant_u32("subtask.ends", &[c.end_tokens.len()], c.end_tokens.clone()),
            state: g.persistent("subtask.state", &[greedy::state_len(b, t)], Dtype::U32),
            m: ge.ta + ge.n,
        }
    }
}

/// What one decoder recording reads.
struct Dec<'a> {
    c: &'a SubtaskConfig,
    w: &'a SubtaskWeights,
    s: &'a SubtaskBufs,
    /// Samples, width, vocabulary.
    b: usize,
    d: usize,
    vocab: usize,
    eps: f32,
    /// The token row `[B, D]`, its norm `[B, D]`, queries `[B, qw]`,
    /// attention `[B, qw]`, SwiGLU in `[B, 2 ffn]` and out `[B, ffn]`.
    x: Val,
    h: Val,
    q: Val,
    att: Val,
    gu: Val,
    act: Val,
}

impl Fwd {
    /// The subtask decoder after the last step (models with one).
    pub fn subtask(&self, g: &mut Graph) -> Result<()> {
        let (Some(c), Some(w), Some(s)) = (&self.cfg.subtask, &self.w.subtask, &self.b.subtask)
        else {
            return Ok(());
        };
        let ge = &self.layout.g;
        let (b, d) = (ge.b, self.cfg.vl.dim);
        let (qw, kw) = (c.heads * c.head_dim, c.kv_heads * c.head_dim);
        let f32_ = Dtype::F32;
        let dec = Dec {
            c,
            w,
            s,
            b,
            d,
            vocab: w.embed.dim_from_end(1),
            eps: c.eps as f32,
            x: g.temp("x", &[b, d], f32_),
            h: g.temp("h", &[b, d], f32_),
            q: g.temp("q", &[b, qw], f32_),
            att: g.temp("attn", &[b, qw], f32_),
            gu: g.temp("gate_up", &[b, 2 * c.ffn_dim], f32_),
            act: g.temp("act", &[b, c.ffn_dim], f32_),
        };
        let mem_kv = self.memory(g, &dec, kw)?;
        let cache: Vec<Val> = (0..c.layers)
            .map(|i| g.temp(&format!("cache.{i}"), &[b * c.max_tokens, 2 * kw], f32_))
            .collect();
        let logits = g.temp("logits", &[b, dec.vocab], f32_);
        for j in 0..c.max_tokens {
            g.scope(("tokens", j), |g| dec.token(g, j, &mem_kv, &cache, &logits))?;
        }
        Ok(())
    }

    /// `Mem = [mem_action(h_A) ; mem_vl(h_L)]` `[B M, D]` and every layer's
    /// cross-attention K (per-head normed) and V `[B M, 2 kw]`.
    fn memory(&self, g: &mut Graph, dec: &Dec<'_>, kw: usize) -> Result<Vec<Val>> {
        let ge = &self.layout.g;
        let (b, d, m) = (dec.b, dec.d, dec.s.m);
        let mem = g.temp("memory", &[b * m, d], Dtype::F32);
        g.op(
            linear("mem_action", &self.b.xa, &dec.w.mem_action, &mem, b * ge.ta)
                .y_rows(RowMap::grouped(d, ge.ta, m, 0)),
        );
        g.op(linear("mem_vl", &self.b.zvl, &dec.w.mem_vl, &mem, b * ge.n)
            .y_rows(RowMap::grouped(d, ge.n, m, ge.ta)));
        let mut out = Vec::with_capacity(dec.w.layers.len());
        for (i, l) in dec.w.layers.iter().enumerate() {
            let kv = g.temp(&format!("memory.kv.{i}"), &[b * m, 2 * kw], Dtype::F32);
            g.scope(("layers", i), |g| {
                g.scope("cross_attn", |g| {
                    dec.kv(
                        g,
                        &l.cross_attn,
                        &mem,
                        &kv,
                        b * m,
                        RowMap::dense(2 * kw),
                        None,
                    )
                })
            })?;
            out.push(kv);
        }
        Ok(out)
    }
}

impl Dec<'_> {
    /// K and V of `m` rows of `x` into `kv` (cols 0 and kw, rows by `rows`),
    /// K per-head normed and, at a token position, rotated by `rope`.
    #[allow(clippy::too_many_arguments)]
    fn kv(
        &self,
        g: &mut Graph,
        a: &DecoderAttention,
        x: &Val,
        kv: &Val,
        m: usize,
        rows: RowMap,
        rope: Option<&Val>,
    ) -> Result<()> {
        let kw = self.c.kv_heads * self.c.head_dim;
        g.op(linear("k", x, &a.k, &kv.cols(0)?, m).y_rows(rows));
        g.op(linear("v", x, &a.v, &kv.cols(kw)?, m).y_rows(rows));
        let mut norm = HeadNormRope::new("k_norm", &kv.cols(0)?)
            .rows(m)
            .x_rows(rows)
            .heads(self.c.kv_heads, self.c.head_dim)
            .norm(&a.k_norm, self.eps);
        if let Some(r) = rope {
            norm = norm.table(r);
        }
        g.op(norm);
        Ok(())
    }

    /// Queries of the token rows `h` (per-head normed, rotated by `rope`),
    /// attention over `kv`'s rows in `ranges`, `x += o(attn)`.
    fn attend(
        &self,
        g: &mut Graph,
        a: &DecoderAttention,
        (kv, n_keys, ranges): (&Val, usize, &Val),
        rope: Option<&Val>,
    ) -> Result<()> {
        let c = self.c;
        let kw = c.kv_heads * c.head_dim;
        g.op(linear("q", &self.h, &a.q, &self.q, self.b));
        let mut norm = HeadNormRope::new("q_norm", &self.q)
            .rows(self.b)
            .heads(c.heads, c.head_dim)
            .norm(&a.q_norm, self.eps);
        if let Some(r) = rope {
            norm = norm.table(r);
        }
        g.op(norm);
        g.op(AttentionGqa::new(HERE, &self.q, &self.att)
            .kv(kv, kv)
            .rows(self.b, n_keys)
            .heads(c.heads, c.kv_heads)
            .head_dim(c.head_dim)
            .cols(0, 0, kw)
            .q_rows(RowMap::dense(c.heads * c.head_dim))
            .kv_rows(RowMap::dense(2 * kw))
            .ranges(ranges));
        g.op(linear("o", &self.att, &a.o, &self.x, self.b).residual());
        Ok(())
    }

    fn rms(&self, g: &mut Graph, name: &str, weight: &Val) {
        g.op(Norm::rms(name, &self.x, &self.h, weight)
            .rows(self.b)
            .eps(self.eps));
    }

    /// Token `j`: embed the previous argmax (the start token first), the
    /// layers, the head, the argmax and the stop rule.
    fn token(
        &self,
        g: &mut Graph,
        j: usize,
        mem_kv: &[Val],
        cache: &[Val],
        logits: &Val,
    ) -> Result<()> {
        let (c, s, b) = (self.c, self.s, self.b);
        let fed = if j == 0 { &s.start } else { &s.ids };
        g.op(Gather::new("embed_tokens", &self.w.embed, fed, &self.x)
            .rows(b)
            .taps(1));
        let hd = c.head_dim;
        let rope = s.rope.slice(j * b * hd, &[b, hd / 2, 2])?;
        let self_ranges = s.self_ranges.slice(j * b * 2, &[b, 2])?;
        for (i, l) in self.w.layers.iter().enumerate() {
            g.scope(("layers", i), |g| {
                self.layer(g, l, j, (&cache[i], &self_ranges, &rope), &mem_kv[i])
            })?;
        }
        self.rms(g, "norm", &self.w.norm);
        let head = Linear {
            weight: self.w.head.clone().unwrap_or_else(|| self.w.embed.clone()),
            bias: None,
        };
        g.op(linear("lm_head", &self.h, &head, logits, b));
        g.op(Argmax::new("argmax", logits, &s.ids).rows(b, self.vocab));
        g.op(GreedyStep::new("stop", &s.ids, &s.ends, &s.state)
            .dims(b, c.max_tokens)
            .step(j));
        Ok(())
    }

    /// One decoder layer on the token rows at position `j`.
    fn layer(
        &self,
        g: &mut Graph,
        l: &DecoderLayer,
        j: usize,
        (cache, self_ranges, rope): (&Val, &Val, &Val),
        mem_kv: &Val,
    ) -> Result<()> {
        let (c, b) = (self.c, self.b);
        let kw = c.kv_heads * c.head_dim;
        self.rms(g, "ln1", &l.ln1);
        g.scope("self_attn", |g| {
            let rows = RowMap::grouped(2 * kw, 1, c.max_tokens, j);
            self.kv(g, &l.self_attn, &self.h, cache, b, rows, Some(rope))?;
            let keys = (cache, b * c.max_tokens, self_ranges);
            self.attend(g, &l.self_attn, keys, Some(rope))
        })?;
        self.rms(g, "ln2", &l.ln2);
        g.scope("cross_attn", |g| {
            let keys = (mem_kv, b * self.s.m, &self.s.mem_ranges);
            self.attend(g, &l.cross_attn, keys, None)
        })?;
        self.rms(g, "ln3", &l.ln3);
        g.scope("mlp", |g| {
            let f = c.ffn_dim;
            let gu = &self.gu;
            g.op(linear("gate", &self.h, &l.gate, &gu.cols(0)?, b).y_rows(RowMap::dense(2 * f)));
            g.op(linear("up", &self.h, &l.up, &gu.cols(f)?, b).y_rows(RowMap::dense(2 * f)));
            g.op(Swiglu::new("act", gu, &self.act).rows(b));
            g.op(linear("down", &self.act, &l.down, &self.x, b).residual());
            Ok(())
        })
    }
}
