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
use crate::graph::ops_rows::{Gather, Scatter, Swiglu};
use crate::graph::ops_vl::{AttentionGqa, HeadNormRope};
use crate::graph::{CopyRows, Gemm, Graph, Norm, Val};

/// LayerNorm eps of the vision tower (transformers fixes it at 1e-6).
pub const VISION_EPS: f32 = 1e-6;

/// What one recording is specialised to.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct VlShape {
    /// N: prompt tokens.
    pub tokens: usize,
    /// `(t, h, w)` patch grid of every image, in prompt order.
    pub grids: Vec<[usize; 3]>,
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
}

/// The recording state: the graph, the model and the shape.
struct Fwd<'a> {
    g: &'a mut Graph,
    cfg: &'a Qwen3VlConfig,
    w: &'a Qwen3VlWeights<Val>,
    np: usize,
    n: usize,
}

/// Record the whole forward; returns the buffers of a call.
pub fn record(
    g: &mut Graph,
    cfg: &Qwen3VlConfig,
    w: &Qwen3VlWeights<Val>,
    shape: &VlShape,
) -> Result<VlBufs> {
    let bufs = declare(g, cfg, shape);
    let mut f = Fwd {
        g,
        cfg,
        w,
        np: shape.patches(),
        n: shape.tokens,
    };
    // A text-only prompt runs no vision tower.
    let (image, deepstack) = if f.np > 0 {
        let (i, d) = f.vision(&bufs)?;
        (Some(i), d)
    } else {
        (None, Vec::new())
    };
    f.text(&bufs, image.as_ref(), &deepstack)?;
    Ok(bufs)
}

fn declare(g: &mut Graph, cfg: &Qwen3VlConfig, shape: &VlShape) -> VlBufs {
    // A text-only prompt's zero-patch buffers still get one row (no launch
    // reads them).
    let (np, n) = (shape.patches().max(1), shape.tokens);
    let (v, t) = (&cfg.vision, &cfg.text);
    let ni = np / (v.spatial_merge_size * v.spatial_merge_size);
    VlBufs {
        pixels: g.persistent("vl.pixel_values", &[np, v.patch_dim()], Dtype::F32),
        pos_idx: g.persistent("vl.pos_idx", &[np, 4], Dtype::U32),
        pos_w: g.persistent("vl.pos_w", &[np, 4], Dtype::F32),
        vision_rope: g.persistent("vl.vision_rope", &[np, v.head_dim() / 2, 2], Dtype::F32),
        vision_ranges: g.persistent("vl.vision_ranges", &[np, 2], Dtype::U32),
        ids: g.persistent("vl.ids", &[n, 1], Dtype::U32),
        text_rope: g.persistent("vl.text_rope", &[n, t.head_dim / 2, 2], Dtype::F32),
        text_ranges: g.persistent("vl.text_ranges", &[n, 2], Dtype::U32),
        image_rows: g.persistent("vl.image_rows", &[ni.max(1)], Dtype::U32),
        hidden: g.persistent(
            "vl.hidden",
            &[t.num_hidden_layers, n, t.hidden_size],
            Dtype::F32,
        ),
    }
}

/// `y = x W^T + b` over `m` rows (set the output mode with the builder).
fn linear(label: &str, x: &Val, l: &Linear<Val>, y: &Val, m: usize) -> Gemm {
    Gemm::new(label, x, &l.weight, y)
        .rows(m)
        .bias(l.bias.as_ref())
}

impl Fwd<'_> {
    /// The vision tower's affine LayerNorm over `m` rows.
    fn layer_norm(&mut self, label: &str, x: &Val, n: &LayerNorm<Val>, y: &Val, m: usize) {
        let op = Norm::affine(label, x, y, &n.weight, &n.bias);
        self.g.op(op.rows(m).eps(VISION_EPS));
    }

    /// The vision tower: `(merged image features [Ni, D], DeepStack
    /// features [k][Ni, D])`.
    fn vision(&mut self, b: &VlBufs) -> Result<(Val, Vec<Val>)> {
        let v = &self.cfg.vision;
        let (np, hv) = (self.np, v.hidden_size);
        let w = self.w;
        let x = self.g.persistent("vl.visual.x", &[np, hv], Dtype::F32);
        self.g.op(linear(
            "vl.visual.patch_embed",
            &b.pixels,
            &w.vision.patch_embed,
            &x,
            np,
        ));
        self.g.op(
            Gather::new("vl.visual.pos_embed", &w.vision.pos_embed, &b.pos_idx, &x)
                .rows(np)
                .taps(4)
                .weights(&b.pos_w)
                .add(),
        );
        let mut deepstack = Vec::new();
        for (i, blk) in w.vision.blocks.iter().enumerate() {
            self.vision_block(&format!("vl.visual.blocks.{i}"), b, &x, blk)?;
            if let Some(k) = v.deepstack_visual_indexes.iter().position(|&d| d == i) {
                let m = &w.vision.deepstack[k];
                deepstack.push(self.merger(&format!("vl.visual.deepstack.{k}"), &x, m, true)?);
            }
        }
        let image = self.merger("vl.visual.merger", &x, &w.vision.merger, false)?;
        Ok((image, deepstack))
    }

    /// `x += proj(attn(LN1(x)))`, `x += fc2(gelu_tanh(fc1(LN2(x))))`.
    fn vision_block(&mut self, p: &str, b: &VlBufs, x: &Val, w: &VisionBlock<Val>) -> Result<()> {
        let v = &self.cfg.vision;
        let (np, hv, heads, hd) = (self.np, v.hidden_size, v.num_heads, v.head_dim());
        let h = self.g.temp(&format!("{p}.norm1"), &[np, hv], Dtype::F32);
        self.layer_norm(&format!("{p}.norm1"), x, &w.norm1, &h, np);
        let qkv = self.g.temp(&format!("{p}.qkv"), &[np, 3 * hv], Dtype::F32);
        self.g
            .op(linear(&format!("{p}.attn.qkv"), &h, &w.qkv, &qkv, np));
        for (part, col) in [("q", 0), ("k", hv)] {
            self.g.op(
                HeadNormRope::new(&format!("{p}.attn.rope_{part}"), &qkv.cols(col)?)
                    .rows(np)
                    .x_rows(RowMap::dense(3 * hv))
                    .heads(heads, hd)
                    .table(&b.vision_rope),
            );
        }
        let att = self.g.temp(&format!("{p}.attn.out"), &[np, hv], Dtype::F32);
        self.g
            .op(AttentionGqa::new(&format!("{p}.attn"), &qkv, &att)
                .rows(np, np)
                .heads(heads, heads)
                .head_dim(hd)
                .cols(0, hv, 2 * hv)
                .ld(3 * hv)
                .ranges(&b.vision_ranges));
        self.g
            .op(linear(&format!("{p}.attn.proj"), &att, &w.proj, x, np).residual());
        let h2 = self.g.temp(&format!("{p}.norm2"), &[np, hv], Dtype::F32);
        self.layer_norm(&format!("{p}.norm2"), x, &w.norm2, &h2, np);
        let f = self
            .g
            .temp(&format!("{p}.mlp"), &[np, v.intermediate_size], Dtype::F32);
        self.g
            .op(linear(&format!("{p}.mlp.linear_fc1"), &h2, &w.fc1, &f, np).act(Activation::Gelu));
        self.g
            .op(linear(&format!("{p}.mlp.linear_fc2"), &f, &w.fc2, x, np).residual());
        Ok(())
    }

    /// LayerNorm (per token, or over the 4 concatenated tokens of a merge
    /// block when `postshuffle`), then fc1, exact GELU, fc2: `[Ni, D]`.
    fn merger(&mut self, p: &str, x: &Val, w: &Merger<Val>, postshuffle: bool) -> Result<Val> {
        let v = &self.cfg.vision;
        let s2 = v.spatial_merge_size * v.spatial_merge_size;
        let (np, hv, ni) = (self.np, v.hidden_size, self.np / s2);
        let wide = hv * s2;
        let h = self.g.temp(&format!("{p}.norm"), &[np, hv], Dtype::F32);
        if postshuffle {
            let (xs, hs) = (x.reshape(&[ni, wide])?, h.reshape(&[ni, wide])?);
            self.layer_norm(&format!("{p}.norm"), &xs, &w.norm, &hs, ni);
        } else {
            self.layer_norm(&format!("{p}.norm"), x, &w.norm, &h, np);
        }
        let hs = h.reshape(&[ni, wide])?;
        let f = self.g.temp(&format!("{p}.fc1"), &[ni, wide], Dtype::F32);
        self.g
            .op(linear(&format!("{p}.linear_fc1"), &hs, &w.fc1, &f, ni).act(Activation::GeluErf));
        let out = self.g.temp(
            &format!("{p}.out"),
            &[ni, self.cfg.text.hidden_size],
            Dtype::F32,
        );
        self.g
            .op(linear(&format!("{p}.linear_fc2"), &f, &w.fc2, &out, ni));
        Ok(out)
    }

    /// The language model: embeddings with the image features scattered in,
    /// the layers (DeepStack features added after the first ones), the
    /// hidden states written as SPEC section 11 says.
    fn text(&mut self, b: &VlBufs, image: Option<&Val>, deepstack: &[Val]) -> Result<()> {
        let t = &self.cfg.text;
        let (n, d) = (self.n, t.hidden_size);
        let ni = image.map_or(0, |i| i.dim_from_end(1));
        let w = self.w;
        let x = self
            .g
            .persistent("vl.language_model.x", &[n, d], Dtype::F32);
        self.g.op(
            Gather::new("vl.embed_tokens", &w.text.embed_tokens, &b.ids, &x)
                .rows(n)
                .taps(1),
        );
        if let Some(image) = image.filter(|_| ni > 0) {
            self.g
                .op(Scatter::new("vl.image_features", image, &b.image_rows, &x).rows(ni));
        }
        let layers = w.text.layers.len();
        for (i, layer) in w.text.layers.iter().enumerate() {
            let p = format!("vl.language_model.layers.{i}");
            self.text_layer(&p, b, &x, layer)?;
            // transformers captures layers 0..L-2 before their DeepStack add;
            // the last entry is the final norm after it.
            let out = b.hidden.slice(i * n * d, &[n, d])?;
            if i + 1 < layers {
                self.g
                    .op(CopyRows::new(&format!("{p}.hidden"), &x, &out, n, d));
            }
            if let (Some(ds), true) = (deepstack.get(i), ni > 0) {
                self.g.op(
                    Scatter::new(&format!("{p}.deepstack"), ds, &b.image_rows, &x)
                        .rows(ni)
                        .add(),
                );
            }
            if i + 1 == layers {
                self.g
                    .op(Norm::rms("vl.language_model.norm", &x, &out, &w.text.norm)
                        .rows(n)
                        .eps(t.rms_norm_eps as f32));
            }
        }
        Ok(())
    }

    /// `x += o(attn(mrope(norm(q)), mrope(norm(k)), v))` over RMSNorm(x),
    /// then `x += down(silu(gate(h)) * up(h))` over RMSNorm(x).
    fn text_layer(&mut self, p: &str, b: &VlBufs, x: &Val, w: &TextLayer<Val>) -> Result<()> {
        let t = &self.cfg.text;
        let (n, d, hd) = (self.n, t.hidden_size, t.head_dim);
        let (qw, kw) = (t.num_attention_heads * hd, t.num_key_value_heads * hd);
        let ld = qw + 2 * kw;
        let h = self
            .g
            .temp(&format!("{p}.input_layernorm"), &[n, d], Dtype::F32);
        self.g.op(
            Norm::rms(&format!("{p}.input_layernorm"), x, &h, &w.input_layernorm)
                .rows(n)
                .eps(t.rms_norm_eps as f32),
        );
        let qkv = self.g.temp(&format!("{p}.qkv"), &[n, ld], Dtype::F32);
        for (name, lin, col) in [
            ("q_proj", &w.q_proj, 0),
            ("k_proj", &w.k_proj, qw),
            ("v_proj", &w.v_proj, qw + kw),
        ] {
            self.g.op(linear(
                &format!("{p}.self_attn.{name}"),
                &h,
                lin,
                &qkv.cols(col)?,
                n,
            )
            .y_rows(RowMap::dense(ld)));
        }
        for (name, norm, col, heads) in [
            ("q_norm", &w.q_norm, 0, t.num_attention_heads),
            ("k_norm", &w.k_norm, qw, t.num_key_value_heads),
        ] {
            self.g.op(
                HeadNormRope::new(&format!("{p}.self_attn.{name}"), &qkv.cols(col)?)
                    .rows(n)
                    .x_rows(RowMap::dense(ld))
                    .heads(heads, hd)
                    .norm(norm, t.rms_norm_eps as f32)
                    .table(&b.text_rope),
            );
        }
        let att = self
            .g
            .temp(&format!("{p}.self_attn.out"), &[n, qw], Dtype::F32);
        self.g
            .op(AttentionGqa::new(&format!("{p}.self_attn"), &qkv, &att)
                .rows(n, n)
                .heads(t.num_attention_heads, t.num_key_value_heads)
                .head_dim(hd)
                .cols(0, qw, qw + kw)
                .ld(ld)
                .ranges(&b.text_ranges));
        self.g
            .op(linear(&format!("{p}.self_attn.o_proj"), &att, &w.o_proj, x, n).residual());
        let h2 = self.g.temp(
            &format!("{p}.post_attention_layernorm"),
            &[n, d],
            Dtype::F32,
        );
        self.g.op(Norm::rms(
            &format!("{p}.post_attention_layernorm"),
            x,
            &h2,
            &w.post_attention_layernorm,
        )
        .rows(n)
        .eps(t.rms_norm_eps as f32));
        let i = t.intermediate_size;
        let gu = self
            .g
            .temp(&format!("{p}.mlp.gate_up"), &[n, 2 * i], Dtype::F32);
        for (name, lin, col) in [("gate_proj", &w.gate_proj, 0), ("up_proj", &w.up_proj, i)] {
            self.g.op(
                linear(&format!("{p}.mlp.{name}"), &h2, lin, &gu.cols(col)?, n)
                    .y_rows(RowMap::dense(2 * i)),
            );
        }
        let a = self.g.temp(&format!("{p}.mlp.act"), &[n, i], Dtype::F32);
        self.g
            .op(Swiglu::new(&format!("{p}.mlp.act"), &gu, &a).rows(n));
        self.g
            .op(linear(&format!("{p}.mlp.down_proj"), &a, &w.down_proj, x, n).residual());
        Ok(())
    }
}
