//! One transformer block on the GPU, in the order and with the names of
//! `reference::Model::forward`: per stream a modulated LayerNorm, Q/K/V,
//! q/k RMS norm + RoPE; the ONE joint attention of all query streams;
//! per stream the gated output projection, (video) the text
//! cross-attention, and the FFN with its gated residual. A stream's
//! launches are recorded under `{stream}.blocks.{l}`, the joint attention
//! under `blocks.{l}`.

use ewam_kernels::gemm::Activation;
use ewam_kernels::gemm_coop::SKINNY_M;
use ewam_kernels::Result;
use ewam_kernels::RowMap;

use super::forward::Fwd;
use super::layout::input;
use super::weights::{BlockWeights, CrossWeights, Linear};
use crate::graph::{
    linear, Attention, Gate, Graph, Modulation, Norm, RopeTable, Telemetry, Tiles, Val, HERE,
};

/// Where a block writes one stream's Q, K and V.
#[derive(Debug, Clone)]
pub struct QkvOut {
    pub q: Val,
    pub q_rows: RowMap,
    pub k: Val,
    pub v: Val,
    pub kv_rows: RowMap,
}

/// One stream's rows in a pass through the blocks.
#[derive(Debug, Clone)]
pub struct StreamRows {
    /// `video` or `action`: the scope of its launches.
    pub stream: &'static str,
    /// Residual stream `[m, dim]`, updated in place.
    pub x: Val,
    /// Normalised rows `[m, dim]`.
    pub h: Val,
    /// FFN hidden rows `[m, ffn_dim]`.
    pub ffn: Val,
    /// Rows and widths.
    pub m: usize,
    pub dim: usize,
    pub ffn_dim: usize,
    /// Time-embedding projections `[timestep rows, 6 dim]` and each row's timestep row.
    pub e0: Val,
    pub timestep: Val,
    pub qkv: QkvOut,
    pub rope: Option<RopeTable>,
    /// This stream's rows of the attention output `[m, HD]`.
    pub attn_out: Val,
    /// Cross-attention of these rows: tile lists and query rows per sample.
    pub cross: Option<(Tiles, usize)>,
}

impl StreamRows {
    /// Record what `f` records under `{stream}.blocks.{l}`.
    pub fn in_block<R>(
        &self,
        g: &mut Graph,
        l: usize,
        f: impl FnOnce(&mut Graph) -> Result<R>,
    ) -> Result<R> {
        g.scope(self.stream, |g| g.scope(("blocks", l), f))
    }

    /// The block modulation's gate `chunk` of these rows.
    fn gate(&self, w: &BlockWeights, chunk: usize) -> Gate {
        Gate {
            weight: Some((w.modulation.clone(), chunk * self.dim)),
            table: self.e0.clone(),
            table_offset: chunk * self.dim,
            table_ld: 6 * self.dim,
            slots: self.timestep.clone(),
        }
    }

    /// The block modulation's shift chunk `shift` and scale chunk `shift + 1`.
    fn modulation(&self, w: &BlockWeights, shift: usize) -> Modulation {
        Modulation::block(&w.modulation, &self.e0, &self.timestep, self.dim, shift)
    }
}

/// Whether `b` starts `cols` columns after `a` in the same buffer with the
/// same row map: the two outputs are one row range of a GEMM.
fn adjacent(a: &Val, b: &Val, cols: usize) -> bool {
    a.id == b.id && b.offset == a.offset + cols
}

impl Fwd {
    /// Block `l` of the per-step pass: both streams, one joint attention.
    pub fn block(
        &self,
        g: &mut Graph,
        video: &StreamRows,
        action: &StreamRows,
        l: usize,
    ) -> Result<Attention> {
        let streams = [
            (video, &self.w.video.blocks[l]),
            (action, &self.w.action.blocks[l]),
        ];
        for (s, w) in streams {
            s.in_block(g, l, |g| self.attention_in(g, s, w))?;
        }
        let vl = self.t.qkv_vl.as_ref().map(|qkv| (qkv, &self.w.vl[l]));
        if let Some((qkv, w)) = vl {
            g.scope("vl", |g| {
                g.scope(("blocks", l), |g| self.vl_rows_in(g, w, qkv, l))
            })?;
        }
        let joint = g.scope(("blocks", l), |g| self.joint_attention(g, l))?;
        for (s, w) in streams {
            s.in_block(g, l, |g| self.attention_out(g, s, w, l))?;
        }
        if let Some((_, w)) = vl {
            g.scope("vl", |g| {
                g.scope(("blocks", l), |g| self.vl_rows_out(g, w, l))
            })?;
        }
        Ok(joint)
    }

    /// Whether the modulated LayerNorm of `m` rows runs inside the GEMM
    /// that reads them: skinny rows at the f16 precision ([`Fwd::fuse_ln`]).
    fn ln_in_gemm(&self, m: usize) -> bool {
        self.fuse_ln && m <= SKINNY_M
    }

    /// Pre-attention half: `h = LN(x)(1 + m1) + m0`; Q, K, V; q/k norm +
    /// RoPE (the LayerNorm inside the Q/K/V GEMM where [`Fwd::ln_in_gemm`]).
    pub fn attention_in(&self, g: &mut Graph, s: &StreamRows, w: &BlockWeights) -> Result<()> {
        let (o, rope) = (&s.qkv, s.rope.as_ref());
        let md = s.modulation(w, 0);
        let (x, ln) = if self.ln_in_gemm(s.m) {
            (&s.x, Some((md, self.eps)))
        } else {
            g.op(self.modulated_ln("norm1", &s.x, &s.h, md, s.m));
            (&s.h, None)
        };
        g.scope("self_attn", |g| self.qkv(g, s, w, x, ln))?;
        if o.q.id == o.k.id && o.q_rows == o.kv_rows {
            // Q and K of one fused row: one launch.
            g.op(self
                .qk_norm("norm_qk", &o.q, &w.norm_q, s.m, o.q_rows)
                .rope(rope)
                .second(&o.k, &w.norm_k));
        } else {
            g.op(self
                .qk_norm("norm_q", &o.q, &w.norm_q, s.m, o.q_rows)
                .rope(rope));
            g.op(self
                .qk_norm("norm_k", &o.k, &w.norm_k, s.m, o.kv_rows)
                .rope(rope));
        }
        Ok(())
    }

    /// The GEMMs of Q, K and V from rows `x` (normalised by `ln` in the GEMM
    /// when given): one GEMM when the weights are one buffer and the outputs
    /// adjacent columns of one row map (the fused per-step rows), else Q and
    /// one K/V GEMM (the caches), else three.
    fn qkv(
        &self,
        g: &mut Graph,
        s: &StreamRows,
        w: &BlockWeights,
        x: &Val,
        ln: Option<(Modulation, f32)>,
    ) -> Result<()> {
        let (o, hd) = (&s.qkv, w.q.weight.shape[0]);
        let mut gemm = |name: &str, w: &Linear, y: &Val, rows| {
            let gm = linear(name, x, w, y, s.m).y_rows(rows);
            g.op(match &ln {
                Some((md, eps)) => gm.ln(md.clone(), *eps),
                None => gm,
            });
        };
        let same_rows = o.q_rows == o.kv_rows;
        match (&w.qkv, &w.kv) {
            (Some(qkv), _) if same_rows && adjacent(&o.q, &o.k, hd) && adjacent(&o.k, &o.v, hd) => {
                gemm("qkv", qkv, &o.q, o.q_rows);
            }
            (_, Some(kv)) if adjacent(&o.k, &o.v, hd) => {
                gemm("q", &w.q, &o.q, o.q_rows);
                gemm("kv", kv, &o.k, o.kv_rows);
            }
            _ => {
                gemm("q", &w.q, &o.q, o.q_rows);
                gemm("k", &w.k, &o.k, o.kv_rows);
                gemm("v", &w.v, &o.v, o.kv_rows);
            }
        }
        Ok(())
    }

    /// Post-attention half: `x += m2 * O(attn)`, (cross-attention), `x += m5 * FFN(LN(x)(1 + m4) + m3)`.
    pub fn attention_out(
        &self,
        g: &mut Graph,
        s: &StreamRows,
        w: &BlockWeights,
        l: usize,
    ) -> Result<()> {
        g.op(linear("self_attn.o", &s.attn_out, &w.o, &s.x, s.m).gated(s.gate(w, 2)));
        if let (Some(c), Some((tiles, rows))) = (&w.cross, &s.cross) {
            self.cross_attention(g, s, c, l, tiles, *rows)?;
        }
        let md = s.modulation(w, 3);
        if self.ln_in_gemm(s.m) {
            g.op(linear("ffn.0", &s.x, &w.ffn_in, &s.ffn, s.m)
                .ln(md, self.eps)
                .act(Activation::Gelu));
        } else {
            g.op(self.modulated_ln("norm2", &s.x, &s.h, md, s.m));
            g.op(linear("ffn.0", &s.h, &w.ffn_in, &s.ffn, s.m).act(Activation::Gelu));
        }
        g.op(linear("ffn.2", &s.ffn, &w.ffn_out, &s.x, s.m).gated(s.gate(w, 5)));
        Ok(())
    }

    /// `x += O(attn(RMS(Q(LN3(x))), text K/V))` for `rows` video rows per sample.
    fn cross_attention(
        &self,
        g: &mut Graph,
        s: &StreamRows,
        w: &CrossWeights,
        l: usize,
        tiles: &Tiles,
        rows: usize,
    ) -> Result<()> {
        let (m, t) = (self.layout.g.b * rows, &self.t);
        let (q_rows, text_kv) = (RowMap::dense(self.layout.g.hd), &self.b.text_cache[l]);
        g.op(
            Norm::affine("norm3", &s.x, &s.h, &w.norm3_weight, &w.norm3_bias)
                .rows(m)
                .eps(self.eps),
        );
        g.scope("cross_attn", |g| {
            g.op(linear("q", &s.h, &w.q, &t.cross_q, m));
            g.op(self.qk_norm("norm_q", &t.cross_q, &w.norm_q, m, q_rows));
            g.op(self
                .attention(HERE, &t.cross_o, tiles)
                .input(0, Some(&t.cross_q))
                .input(1, Some(text_kv)));
            g.op(linear("o", &t.cross_o, &w.o, &s.x, m).residual());
            Ok(())
        })
    }

    /// The joint masked attention of block `l`: future (+ condition, + VL
    /// under the bidirectional mask) and action queries over condition,
    /// future, action and VL keys; telemetry of every query stream. Marked
    /// [`joint_mark`] for the executor.
    fn joint_attention(&self, g: &mut Graph, l: usize) -> Result<Attention> {
        let (b, t, lay) = (&self.b, &self.t, &self.layout);
        let tel = Telemetry {
            buffer: b.telemetry.clone(),
            base: l * lay.telemetry_tiles() * self.heads * 5,
            step_stride: self.telemetry_per_step,
        };
        let a = g.op_kept(
            self.attention("joint_attn", &t.attn_out, &b.tiles_joint)
                .input(input::VIDEO, Some(&t.qkv_video))
                .input(input::ACTION, Some(&t.qkv_action))
                .input(input::CONDITION, b.cond_cache.get(l))
                .input(input::VL, t.qkv_vl.as_ref().or(b.vl_cache.get(l)))
                .telemetry(tel, &b.cur_step)
                .split_action(),
        );
        g.mark(joint_mark(l))?;
        Ok(a)
    }
}

/// The mark (and label) of block `l`'s joint attention.
pub fn joint_mark(l: usize) -> String {
    format!("blocks.{l}.joint_attn")
}
