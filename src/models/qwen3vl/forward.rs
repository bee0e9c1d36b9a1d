//! The Qwen3-VL GPU forward on the graph layer, in the order and with the
//! names of the CPU reference ([`super::reference`]) and of transformers'
//! `Qwen3VLModel`: the vision tower (patch embedding, interpolated position
//! embedding, blocks with 2D RoPE, merger and DeepStack mergers), then the
//! language model (embedding gather, image features scattered in, layers
//! with per-head q/k norms, mRoPE and GQA causal attention, DeepStack adds)
//! writing the SPEC section 11 hidden states `[L, N, D]`.
//!
//! One recording serves every call of one [`VlShape`] (token count and
//! image grids); the per-call tables (token ids, position-embedding taps,
//! rotary angles, attention ranges, image-token rows) are persistent
//! buffers the engine rewrites before each call.

use ewam_kernels::gemm::Activation;
use ewam_kernels::{Dtype, Result, RowMap};

use super::config::Qwen3VlConfig;
use super::weights::{LayerNorm, Linear, Merger, Qwen3VlWeights, TextLayer, VisionBlock};
use crate::graph::ops_decode::{Argmax, GreedyStep};
use crate::graph::ops_rows::{Gather, Scatter, Swiglu};
use crate::graph::ops_vl::{AttentionGqa, HeadNormRope};
use crate::graph::{linear, CopyRows, Graph, Norm, Projection, Val, HERE};

/// LayerNorm eps of the vision tower (transformers fixes it at 1e-6).
pub const VISION_EPS: f32 = 1e-6;

/// What one recording is specialised to.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct VlShape {
    /// N: prompt tokens.
    pub tokens: usize,
    /// `(t, h, w)` patch grid of every image, in prompt order.
    pub grids: Vec<[usize; 3]>,
    /// Greedy tokens to generate after the prompt (0: none; SPEC section 12).
    pub generate: usize,
}

impl VlShape {
    /// Vision patches over all images.
    pub fn patches(&self) -> usize {
        self.grids.iter().map(|g| g[0] * g[1] * g[2]).sum()
    }
}

/// The buffers a call writes (inputs and tables) and reads (the output).
#[derive(Debug, Clone)]
pub struct VlBufs {
    /// `[Np, 3 * T * P * P]` flattened patches (merge-block order).
    pub pixels: Val,
    /// `[Np, 4]` u32 / f32: bilinear taps of the position embedding.
    pub pos_idx: Val,
    pub pos_w: Val,
    /// `[Np, head_dim_v / 2, 2]`: vision rotary (cos, sin) per patch.
    pub vision_rope: Val,
    /// `[Np, 2]` u32: each patch's key range (its image).
    pub vision_ranges: Val,
    /// `[N]` u32: token ids.
    pub ids: Val,
    /// `[N, head_dim / 2, 2]`: mRoPE (cos, sin) per token.
    pub text_rope: Val,
    /// `[N, 2]` u32: causal key ranges.
    pub text_ranges: Val,
    /// `[Ni]` u32: the rows of the image tokens (`<|image_pad|>`).
    pub image_rows: Val,
    /// `[L, N, D]`: SPEC section 11's hidden states.
    pub hidden: Val,
    /// Greedy generation's tables and state (`generate > 0`).
    pub gen: Option<GenBufs>,
}

/// Greedy generation after the prompt: `G` new tokens at rows `N + i` of
/// every layer's fused Q/K/V buffer (the prompt's rows are the K/V cache).
#[derive(Debug, Clone)]
pub struct GenBufs {
    /// `[G, head_dim / 2, 2]`: mRoPE (cos, sin) of new token i, position
    /// `max(prompt positions) + 1 + i` on all three axes (per call).
    pub rope: Val,
    /// u32 `[G, 2]`: new token i's causal key range `(0, N + i + 1)`.
    pub ranges: Val,
    /// u32 `[1]`: each new token's argmax; `[n_end]` the end ids.
    pub ids: Val,
    pub ends: Val,
    /// u32 `[G + 2]`: tokens, length, done ([`ewam_kernels::greedy`]).
    pub state: Val,
}

/// What the recording reads: the model and the shape.
struct Fwd<'a> {
    cfg: &'a Qwen3VlConfig,
    w: &'a Qwen3VlWeights<Val>,
    np: usize,
    n: usize,
    /// Tokens to generate.
    generate: usize,
}

/// The rows one pass of the text layers runs on: `m` rows of the residual
/// stream, whose Q/K/V go to rows `at` of a layer's fused buffer, rotated
/// by `rope` (`[m, head_dim / 2, 2]`), attending to keys `ranges` (`[m, 2]`)
/// of the buffer's first `n_keys` rows.
struct Rows {
    m: usize,
    at: RowMap,
    rope: Val,
    ranges: Val,
    n_keys: usize,
}

/// Record the whole forward; returns the buffers of a call. `eos`: the ids
/// generation stops before (the checkpoint's `eos_token_id`; read when
/// `shape.generate > 0`).
pub fn record(
    g: &mut Graph,
    cfg: &Qwen3VlConfig,
    w: &Qwen3VlWeights<Val>,
    shape: &VlShape,
    eos: &[u32],
) -> Result<VlBufs> {
    let f = Fwd {
        cfg,
        w,
        np: shape.patches(),
        n: shape.tokens,
        generate: shape.generate,
    };
    g.scope("vl", |g| {
        let bufs = declare(g, cfg, shape, eos);
        // A text-only prompt runs no vision tower.
        let (image, deepstack) = if f.np > 0 {
            let (i, d) = g.scope("visual", |g| f.vision(g, &bufs))?;
            (Some(i), d)
        } else {
            (None, Vec::new())
        };
        f.text(g, &bufs, image.as_ref(), &deepstack)?;
        Ok(bufs)
    })
}

/// The call's buffers, in the `vl` scope.
fn declare(g: &mut Graph, cfg: &Qwen3VlConfig, shape: &VlShape, eos: &[u32]) -> VlBufs {
    // A text-only prompt's zero-patch buffers still get one row (no launch
    // reads them).
    let (np, n) = (shape.patches().max(1), shape.tokens);
    let (v, t) = (&cfg.vision, &cfg.text);
    let ni = np / (v.spatial_merge_size * v.spatial_merge_size);
    VlBufs {
        pixels: g.persistent("pixel_values", &[np, v.patch_dim()], Dtype::F32),
        pos_idx: g.persistent("pos_idx", &[np, 4], Dtype::U32),
        pos_w: g.persistent("pos_w", &[np, 4], Dtype::F32),
        vision_rope: g.persistent("vision_rope", &[np, v.head_dim() / 2, 2], Dtype::F32),
        vision_ranges: g.persistent("vision_ranges", &[np, 2], Dtype::U32),
        ids: g.persistent("ids", &[n, 1], Dtype::U32),
        text_rope: g.persistent("text_rope", &[n, t.head_dim / 2, 2], Dtype::F32),
        text_ranges: g.persistent("text_ranges", &[n, 2], Dtype::U32),
        image_rows: g.persistent("image_rows", &[ni.max(1)], Dtype::U32),
        hidden: g.persistent(
            "hidden",
            &[t.num_hidden_layers, n, t.hidden_size],
            Dtype::F32,
        ),
        gen: (shape.generate > 0).then(|| {
            let gn = shape.generate;
            // No end id: one no vocabulary holds.
            let ends = if eos.is_empty() {
                vec![u32::MAX]
            } else {
                eos.to_vec()
            };
            let ranges = (0..gn).flat_map(|i| [0, (n + i + 1) as u32]).collect();
            GenBufs {
                rope: g.persistent("generate.rope", &[gn, t.head_dim / 2, 2], Dtype::F32),
                ranges: g.constant_u32("generate.ranges", &[gn, 2], ranges),
                ids: g.persistent("generate.ids", &[1], Dtype::U32),
                ends: g.constant_u32("generate.ends", &[ends.len()], ends),
                state: g.persistent(
                    "generate.state",
                    &[ewam_kernels::greedy::state_len(1, gn)],
                    Dtype::U32,
                ),
            }
        }),
    }
}

impl Projection for Linear<Val> {
    fn weight(&self) -> &Val {
        &self.weight
    }
    fn bias(&self) -> Option<&Val> {
        self.bias.as_ref()
    }
}

/// An f32 temporary `[rows, cols]`.
fn temp(g: &mut Graph, name: &str, rows: usize, cols: usize) -> Val {
    g.temp(name, &[rows, cols], Dtype::F32)
}

/// The vision tower's affine LayerNorm of `m` rows of `x` into `y`.
fn layer_norm(g: &mut Graph, name: &str, x: &Val, n: &LayerNorm<Val>, y: &Val, m: usize) {
    g.op(Norm::affine(name, x, y, &n.weight, &n.bias)
        .rows(m)
        .eps(VISION_EPS));
}

impl Fwd<'_> {
    /// The language model's RMSNorm of `m` rows of `x` into `y`.
    fn rms_norm(&self, g: &mut Graph, name: &str, x: &Val, weight: &Val, y: &Val, m: usize) {
        let eps = self.cfg.text.rms_norm_eps as f32;
        g.op(Norm::rms(name, x, y, weight).rows(m).eps(eps));
    }

    /// The vision tower: `(merged image features [Ni, D], DeepStack
    /// features [k][Ni, D])`.
    fn vision(&self, g: &mut Graph, b: &VlBufs) -> Result<(Val, Vec<Val>)> {
        let (v, w) = (&self.cfg.vision, &self.w.vision);
        let np = self.np;
        let x = g.persistent("x", &[np, v.hidden_size], Dtype::F32);
        g.op(linear("patch_embed", &b.pixels, &w.patch_embed, &x, np));
        g.op(Gather::new("pos_embed", &w.pos_embed, &b.pos_idx, &x)
            .rows(np)
            .taps(4)
            .weights(&b.pos_w)
            .add());
        let mut deepstack = Vec::new();
        for (i, blk) in w.blocks.iter().enumerate() {
            g.scope(("blocks", i), |g| self.vision_block(g, b, &x, blk))?;
            if let Some(k) = v.deepstack_visual_indexes.iter().position(|&d| d == i) {
                let m = &w.deepstack[k];
                deepstack.push(g.scope(("deepstack", k), |g| self.merger(g, &x, m, true))?);
            }
        }
        let image = g.scope("merger", |g| self.merger(g, &x, &w.merger, false))?;
        Ok((image, deepstack))
    }

    /// `x += proj(attn(LN1(x)))`, `x += fc2(gelu_tanh(fc1(LN2(x))))`.
    fn vision_block(&self, g: &mut Graph, b: &VlBufs, x: &Val, w: &VisionBlock<Val>) -> Result<()> {
        let v = &self.cfg.vision;
        let (np, hv, heads, hd) = (self.np, v.hidden_size, v.num_heads, v.head_dim());
        let h = temp(g, "norm1", np, hv);
        layer_norm(g, "norm1", x, &w.norm1, &h, np);
        let qkv = temp(g, "qkv", np, 3 * hv);
        g.scope("attn", |g| {
            g.op(linear("qkv", &h, &w.qkv, &qkv, np));
            for (part, col) in [("rope_q", 0), ("rope_k", hv)] {
                g.op(HeadNormRope::new(part, &qkv.cols(col)?)
                    .rows(np)
                    .x_rows(RowMap::dense(3 * hv))
                    .heads(heads, hd)
                    .table(&b.vision_rope));
            }
            let att = temp(g, "out", np, hv);
            g.op(AttentionGqa::new(HERE, &qkv, &att)
                .rows(np, np)
                .heads(heads, heads)
                .head_dim(hd)
                .cols(0, hv, 2 * hv)
                .ld(3 * hv)
                .ranges(&b.vision_ranges));
            g.op(linear("proj", &att, &w.proj, x, np).residual());
            Ok(())
        })?;
        let h2 = temp(g, "norm2", np, hv);
        layer_norm(g, "norm2", x, &w.norm2, &h2, np);
        g.scope("mlp", |g| {
            let f = temp(g, HERE, np, v.intermediate_size);
            g.op(linear("linear_fc1", &h2, &w.fc1, &f, np).act(Activation::Gelu));
            g.op(linear("linear_fc2", &f, &w.fc2, x, np).residual());
            Ok(())
        })
    }

    /// LayerNorm (per token, or over the 4 concatenated tokens of a merge
    /// block when `postshuffle`), then fc1, exact GELU, fc2: `[Ni, D]`.
    fn merger(&self, g: &mut Graph, x: &Val, w: &Merger<Val>, postshuffle: bool) -> Result<Val> {
        let v = &self.cfg.vision;
        let s2 = v.spatial_merge_size * v.spatial_merge_size;
        let (np, hv, ni) = (self.np, v.hidden_size, self.np / s2);
        let wide = hv * s2;
        let h = temp(g, "norm", np, hv);
        let hs = h.reshape(&[ni, wide])?;
        if postshuffle {
            layer_norm(g, "norm", &x.reshape(&[ni, wide])?, &w.norm, &hs, ni);
        } else {
            layer_norm(g, "norm", x, &w.norm, &h, np);
        }
        let f = temp(g, "fc1", ni, wide);
        g.op(linear("linear_fc1", &hs, &w.fc1, &f, ni).act(Activation::GeluErf));
        let out = temp(g, "out", ni, self.cfg.text.hidden_size);
        g.op(linear("linear_fc2", &f, &w.fc2, &out, ni));
        Ok(out)
    }

    /// The language model: embeddings with the image features scattered in,
    /// the layers (DeepStack features added after the first ones), the
    /// hidden states written as SPEC section 11 says; then, when the shape
    /// asks for it, greedy generation ([`Fwd::generate`]).
    fn text(
        &self,
        g: &mut Graph,
        b: &VlBufs,
        image: Option<&Val>,
        deepstack: &[Val],
    ) -> Result<()> {
        let (t, w) = (&self.cfg.text, &self.w.text);
        let (n, d) = (self.n, t.hidden_size);
        let ni = image.map_or(0, |i| i.dim_from_end(1));
        let x = g.persistent("language_model.x", &[n, d], Dtype::F32);
        g.op(Gather::new("embed_tokens", &w.embed_tokens, &b.ids, &x)
            .rows(n)
            .taps(1));
        if let Some(image) = image.filter(|_| ni > 0) {
            g.op(Scatter::new("image_features", image, &b.image_rows, &x).rows(ni));
        }
        let ld = self.qkv_width();
        let cache_rows = n + self.generate;
        let qkvs = g.scope("language_model", |g| {
            let layers = w.layers.len();
            let mut qkvs = Vec::with_capacity(layers);
            for (i, layer) in w.layers.iter().enumerate() {
                // transformers captures layers 0..L-2 before their DeepStack
                // add; the last entry is the final norm after it.
                let out = b.hidden.slice(i * n * d, &[n, d])?;
                let qkv = g.scope(("layers", i), |g| {
                    // The prompt's rows, then the generated tokens' (K/V cache).
                    let qkv = temp(g, "qkv", cache_rows, ld);
                    let rows = Rows {
                        m: n,
                        at: RowMap::dense(ld),
                        rope: b.text_rope.clone(),
                        ranges: b.text_ranges.clone(),
                        n_keys: n,
                    };
                    self.text_layer(g, &rows, &x, &qkv, layer)?;
                    if i + 1 < layers {
                        g.op(CopyRows::new("hidden", &x, &out, n, d));
                    }
                    if let (Some(ds), true) = (deepstack.get(i), ni > 0) {
                        g.op(Scatter::new("deepstack", ds, &b.image_rows, &x)
                            .rows(ni)
                            .add());
                    }
                    Ok(qkv)
                })?;
                qkvs.push(qkv);
                if i + 1 == layers {
                    self.rms_norm(g, "norm", &x, &w.norm, &out, n);
                }
            }
            Ok(qkvs)
        })?;
        if let Some(gen) = &b.gen {
            g.scope("generate", |g| self.generate(g, b, gen, &qkvs))?;
        }
        Ok(())
    }

    /// Columns of a layer's fused Q/K/V rows.
    fn qkv_width(&self) -> usize {
        let t = &self.cfg.text;
        (t.num_attention_heads + 2 * t.num_key_value_heads) * t.head_dim
    }

    /// Greedy generation (SPEC section 12): the head on the prompt's last
    /// final-normed row gives token 0; token i - 1 is fed at row `N + i - 1`
    /// of every layer (its K/V appended to the prompt's), the head on its
    /// final norm gives token i; argmax and the stop rule after each, all
    /// in this recording.
    fn generate(&self, g: &mut Graph, b: &VlBufs, gen: &GenBufs, qkvs: &[Val]) -> Result<()> {
        let (t, w) = (&self.cfg.text, &self.w.text);
        let (n, d, gn) = (self.n, t.hidden_size, self.generate);
        let (hd, ld) = (t.head_dim, self.qkv_width());
        let head = Linear {
            weight: w.head().clone(),
            bias: None,
        };
        let vocab = t.vocab_size;
        let logits = temp(g, "logits", 1, vocab);
        let h = temp(g, "norm", 1, d);
        let last = b
            .hidden
            .slice(((t.num_hidden_layers - 1) * n + n - 1) * d, &[1, d])?;
        for i in 0..gn {
            g.scope(("tokens", i), |g| {
                let normed = if i == 0 {
                    last.clone()
                } else {
                    let x = g.temp("x", &[1, d], Dtype::F32);
                    g.op(Gather::new("embed_tokens", &w.embed_tokens, &gen.ids, &x)
                        .rows(1)
                        .taps(1));
                    let k = i - 1;
                    let rows = Rows {
                        m: 1,
                        at: RowMap::grouped(ld, 1, 1, n + k),
                        rope: gen.rope.slice(k * hd, &[1, hd / 2, 2])?,
                        ranges: gen.ranges.slice(k * 2, &[1, 2])?,
                        n_keys: n + gn,
                    };
                    for (l, (layer, qkv)) in w.layers.iter().zip(qkvs).enumerate() {
                        g.scope(("layers", l), |g| self.text_layer(g, &rows, &x, qkv, layer))?;
                    }
                    self.rms_norm(g, "norm", &x, &w.norm, &h, 1);
                    h.clone()
                };
                g.op(linear("lm_head", &normed, &head, &logits, 1));
                g.op(Argmax::new("argmax", &logits, &gen.ids).rows(1, vocab));
                g.op(GreedyStep::new("stop", &gen.ids, &gen.ends, &gen.state)
                    .dims(1, gn)
                    .step(i));
                Ok(())
            })?;
        }
        Ok(())
    }

    /// `x += o(attn(mrope(norm(q)), mrope(norm(k)), v))` over RMSNorm(x),
    /// then `x += down(silu(gate(h)) * up(h))` over RMSNorm(x), on `rows.m`
    /// rows of `x` whose Q/K/V go to the rows `rows.at` of `qkv`.
    fn text_layer(
        &self,
        g: &mut Graph,
        rows: &Rows,
        x: &Val,
        qkv: &Val,
        w: &TextLayer<Val>,
    ) -> Result<()> {
        let t = &self.cfg.text;
        let (m, d, hd) = (rows.m, t.hidden_size, t.head_dim);
        let (qw, kw) = (t.num_attention_heads * hd, t.num_key_value_heads * hd);
        let h = temp(g, "input_layernorm", m, d);
        self.rms_norm(g, "input_layernorm", x, &w.input_layernorm, &h, m);
        g.scope("self_attn", |g| {
            for (name, lin, col) in [
                ("q_proj", &w.q_proj, 0),
                ("k_proj", &w.k_proj, qw),
                ("v_proj", &w.v_proj, qw + kw),
            ] {
                g.op(linear(name, &h, lin, &qkv.cols(col)?, m).y_rows(rows.at));
            }
            for (name, norm, col, heads) in [
                ("q_norm", &w.q_norm, 0, t.num_attention_heads),
                ("k_norm", &w.k_norm, qw, t.num_key_value_heads),
            ] {
                g.op(HeadNormRope::new(name, &qkv.cols(col)?)
                    .rows(m)
                    .x_rows(rows.at)
                    .heads(heads, hd)
                    .norm(norm, t.rms_norm_eps as f32)
                    .table(&rows.rope));
            }
            let att = temp(g, "out", m, qw);
            g.op(AttentionGqa::new(HERE, qkv, &att)
                .rows(m, rows.n_keys)
                .heads(t.num_attention_heads, t.num_key_value_heads)
                .head_dim(hd)
                .cols(0, qw, qw + kw)
                .q_rows(rows.at)
                .kv_rows(RowMap::dense(rows.at.ld))
                .ranges(&rows.ranges));
            g.op(linear("o_proj", &att, &w.o_proj, x, m).residual());
            Ok(())
        })?;
        let h2 = temp(g, "post_attention_layernorm", m, d);
        self.rms_norm(
            g,
            "post_attention_layernorm",
            x,
            &w.post_attention_layernorm,
            &h2,
            m,
        );
        let i = t.intermediate_size;
        g.scope("mlp", |g| {
            let gu = temp(g, "gate_up", m, 2 * i);
            for (name, lin, col) in [("gate_proj", &w.gate_proj, 0), ("up_proj", &w.up_proj, i)] {
                g.op(linear(name, &h2, lin, &gu.cols(col)?, m).y_rows(RowMap::dense(2 * i)));
            }
            let a = temp(g, "act", m, i);
            g.op(Swiglu::new("act", &gu, &a).rows(m));
            g.op(linear("down_proj", &a, &w.down_proj, x, m).residual());
            Ok(())
        })
    }
}
