//! The plain CPU reference of Qwen3-VL (`Qwen3VLModel.forward` of
//! transformers 5.x for images and text): the oracle of the GPU path.
//!
//! Storage is f32; dot products and norms accumulate in f64 (the building
//! blocks of [`crate::models::ewam::reference`]); nothing is fused or cached. With `n`
//! patches, `m` the merge size, `D` the text width:
//!
//! ```text
//! vision (per call, all images packed, patches in merge-block order):
//!   x = pixel_values [n, C*T*P*P] W_patch^T + b               Conv3d, kernel = stride
//!   x += sum_4 taps w_k pos_embed[i_k]                         bilinear, align_corners
//!   block i: x += proj(attn(LN1(x)))   qkv bias, 2D rotary (row, col), per frame only
//!            x += fc2(gelu_tanh(fc1(LN2(x))))
//!            if i in deepstack_visual_indexes: feature = Merger_j(x) (LN over m*m*hidden)
//!   embeds = Merger(x): LN(hidden) per patch, m*m patches concatenated, fc1, erf GELU, fc2
//! text:
//!   h = embed_tokens[ids]; h[image tokens] = embeds (in order)
//!   layer l: h += o(attn(RoPE(RMS_q(q(RMS(h)))), RoPE(RMS_k(k(.))), v(.)))   causal, GQA
//!            h += down(silu(gate(RMS(h))) * up(RMS(h)))
//!            hidden[l] = h (l < L-1);  h[image tokens] += feature_l (l < #features)
//!   hidden[L-1] = RMS_final(h)
//! ```
//!
//! `hidden[l]` is transformers' `hidden_states[l + 1]` (SPEC section 11): the
//! decoder layer outputs as the layer hooks capture them, before the DeepStack
//! addition, the last one replaced by the final norm. DeepStack features are
//! produced (and added) in block order; feature k comes from merger
//! `deepstack_visual_indexes.index(block)` as in transformers.

use ewam_kernels::gemm::{gelu_cpu, silu_cpu};

use super::config::{Qwen3VlConfig, TextConfig, VisionConfig};
use super::positions::{self, Grid};
use super::weights::{HostTensor, HostWeights, LayerNorm, Linear, Merger, TextLayer, VisionBlock};
use crate::math::{dot, layernorm, rmsnorm};
use crate::{Error, Result};

/// LayerNorm epsilon of every vision norm (`nn.LayerNorm(..., eps=1e-6)`).
pub const VISION_LN_EPS: f64 = 1e-6;

/// What the vision tower gives the language model.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionOut {
    /// Merged image tokens `[tokens, out_hidden]`, image after image.
    pub embeds: Vec<f32>,
    /// DeepStack features `[k][tokens, out_hidden]`, in block order.
    pub deepstack: Vec<Vec<f32>>,
    /// Merged tokens of all images.
    pub tokens: usize,
}

/// One forward pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Out {
    /// `[L][N * D]`: `hidden_states[1..=L]` (module docs).
    pub hidden: Vec<Vec<f32>>,
    /// The decoder's input `[N, D]`: token embeddings with image features scattered in.
    pub embeds: Vec<f32>,
    /// 3D rotary positions `(t, h, w)` per token.
    pub positions: Vec<[i64; 3]>,
    /// The vision tower's outputs (absent without images).
    pub vision: Option<VisionOut>,
}

/// `erf(x)` in f64: `2/sqrt(pi) e^{-x^2} sum_n 2^n x^{2n+1} / (1*3*...*(2n+1))`
/// (all terms positive, so no cancellation; relative error ~1e-16) for
/// `|x| < 6`, `+-1` beyond (where `1 - erf < 3e-17`).
pub fn erf(x: f64) -> f64 {
    let a = x.abs();
    if a >= 6.0 {
        return x.signum();
    }
    if a == 0.0 {
        return x;
    }
    let x2 = a * a;
    let (mut term, mut sum) = (a, a);
    for n in 1..1000 {
        term *= 2.0 * x2 / (2 * n + 1) as f64;
        sum += term;
        if term <= sum * 1e-17 {
            break;
        }
    }
    let r = 2.0 / std::f64::consts::PI.sqrt() * (-x2).exp() * sum;
    r.min(1.0).copysign(x)
}

/// Exact GELU `x/2 (1 + erf(x / sqrt 2))` (`nn.GELU()`).
pub fn gelu_erf(v: f32) -> f32 {
    let x = v as f64;
    (0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))) as f32
}

fn lin(x: &[f32], l: &Linear<HostTensor>) -> Vec<f32> {
    let bias = l.bias.as_ref().map(|b| b.data.as_slice());
    crate::models::ewam::reference::linear(x, &l.weight.data, bias, l.weight.shape[0])
}

fn ln(x: &[f32], n: &LayerNorm<HostTensor>) -> Vec<f32> {
    layernorm(
        x,
        n.weight.data.len(),
        VISION_LN_EPS,
        Some(&n.weight.data),
        Some(&n.bias.data),
    )
}

fn add(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a = (*a as f64 + *b as f64) as f32;
    }
}

/// Rotate every head of `x` `[n, heads * hd]` by its row of `table`
/// (`[n, hd/2, 2]`, [`positions::cos_sin`]).
fn rotate_rows(x: &mut [f32], hd: usize, table: &[f32]) {
    let w = x.len() / (table.len() / hd).max(1);
    for (r, row) in x.chunks_exact_mut(w).enumerate() {
        let t = &table[r * hd..(r + 1) * hd];
        for head in row.chunks_exact_mut(hd) {
            positions::rotate_half(head, t);
        }
    }
}

/// `softmax(q k^T / sqrt(hd)) v` per head over `n` rows (keys `j <= i` only
/// when `causal`); q `[n, heads*hd]`, k/v `[n, kv_heads*hd]`, query head `j`
/// reads key/value head `j / (heads / kv_heads)` (`repeat_kv`).
pub fn attend(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    kv_heads: usize,
    hd: usize,
    causal: bool,
) -> Vec<f32> {
    let (qw, kw) = (heads * hd, kv_heads * hd);
    let n = q.len() / qw;
    let scale = 1.0 / (hd as f64).sqrt();
    let mut out = vec![0f32; n * qw];
    let mut p = vec![0f64; n];
    let mut o = vec![0f64; hd];
    for h in 0..heads {
        let kh = h / (heads / kv_heads);
        for i in 0..n {
            let qi = &q[i * qw + h * hd..][..hd];
            let nk = if causal { i + 1 } else { n };
            let mut max = f64::NEG_INFINITY;
            for j in 0..nk {
                p[j] = dot(qi, &k[j * kw + kh * hd..][..hd]) * scale;
                max = max.max(p[j]);
            }
            let mut sum = 0.0;
            for pj in &mut p[..nk] {
                *pj = (*pj - max).exp();
                sum += *pj;
            }
            o.iter_mut().for_each(|e| *e = 0.0);
            for j in 0..nk {
                let vj = &v[j * kw + kh * hd..][..hd];
                for d in 0..hd {
                    o[d] += p[j] * vj[d] as f64;
                }
            }
            for d in 0..hd {
                out[i * qw + h * hd + d] = (o[d] / sum) as f32;
            }
        }
    }
    out
}

/// `Qwen3VLVisionAttention`: fused qkv, 2D rotary, attention within each
/// segment (frame), output projection.
fn vision_attention(
    x: &[f32],
    blk: &VisionBlock<HostTensor>,
    v: &VisionConfig,
    rope: &[f32],
    segments: &[std::ops::Range<usize>],
) -> Vec<f32> {
    let (h, heads, hd) = (v.hidden_size, v.num_heads, v.head_dim());
    let qkv = lin(x, &blk.qkv);
    let n = qkv.len() / (3 * h);
    let part = |s: usize| -> Vec<f32> {
        (0..n)
            .flat_map(|r| qkv[r * 3 * h + s * h..][..h].iter().copied())
            .collect()
    };
    let (mut q, mut k, val) = (part(0), part(1), part(2));
    rotate_rows(&mut q, hd, rope);
    rotate_rows(&mut k, hd, rope);
    let mut out = vec![0f32; n * h];
    for seg in segments {
        let rows = seg.start * h..seg.end * h;
        let o = attend(
            &q[rows.clone()],
            &k[rows.clone()],
            &val[rows.clone()],
            heads,
            heads,
            hd,
            false,
        );
        out[rows].copy_from_slice(&o);
    }
    lin(&out, &blk.proj)
}

/// `Qwen3VLVisionBlock`.
fn vision_block(
    x: &[f32],
    blk: &VisionBlock<HostTensor>,
    v: &VisionConfig,
    rope: &[f32],
    segments: &[std::ops::Range<usize>],
) -> Vec<f32> {
    let mut x = x.to_vec();
    let a = vision_attention(&ln(&x, &blk.norm1), blk, v, rope, segments);
    add(&mut x, &a);
    let mut f = lin(&ln(&x, &blk.norm2), &blk.fc1);
    f.iter_mut().for_each(|e| *e = gelu_cpu(*e));
    add(&mut x, &lin(&f, &blk.fc2));
    x
}

/// `Qwen3VLVisionPatchMerger`: LayerNorm per patch (`hidden`) or, with
/// `postshuffle`, over the `m*m` concatenated patches; then `m*m` consecutive
/// patches are one row of `fc1`, erf GELU, `fc2`.
fn patch_merger(x: &[f32], m: &Merger<HostTensor>) -> Vec<f32> {
    // The norm's width tells the two kinds apart; the [n/(m*m), m*m*hidden]
    // view is the same buffer either way.
    let mut y = lin(&ln(x, &m.norm), &m.fc1);
    y.iter_mut().for_each(|e| *e = gelu_erf(*e));
    lin(&y, &m.fc2)
}

fn pixel_err(message: String) -> Error {
    Error::arg("qwen3vl vision", "pixel_values", message)
}

/// The patch embedding plus the interpolated learned position embedding.
fn embed_patches(w: &HostWeights, v: &VisionConfig, pixels: &[f32], grids: &[Grid]) -> Vec<f32> {
    let h = v.hidden_size;
    let mut x = lin(pixels, &w.vision.patch_embed);
    let taps = positions::pos_embed_taps(grids, v.grid_side(), v.spatial_merge_size);
    let table = &w.vision.pos_embed.data;
    for (row, t) in x.chunks_exact_mut(h).zip(&taps) {
        for (d, e) in row.iter_mut().enumerate() {
            let p: f64 = (0..4)
                .map(|k| t.weight[k] as f64 * table[t.index[k] as usize * h + d] as f64)
                .sum();
            *e = (*e as f64 + p) as f32;
        }
    }
    x
}

/// The vision tower (`Qwen3VLVisionModel.forward`): `pixel_values`
/// `[n, C*T*P*P]` for the images of `grids`, packed in order.
pub fn vision(
    w: &HostWeights,
    cfg: &Qwen3VlConfig,
    pixel_values: &[f32],
    grids: &[Grid],
) -> Result<VisionOut> {
    let v = &cfg.vision;
    let n = positions::check_grids(v, grids)?;
    if pixel_values.len() != n * v.patch_dim() {
        return Err(pixel_err(format!(
            "{} values, expected {n} patches x {} = {} for grids {grids:?}",
            pixel_values.len(),
            v.patch_dim(),
            n * v.patch_dim()
        )));
    }
    if let Some(i) = pixel_values.iter().position(|x| !x.is_finite()) {
        return Err(pixel_err(format!("value {i} is {}", pixel_values[i])));
    }
    let mut x = embed_patches(w, v, pixel_values, grids);
    let rc = positions::patch_positions(grids, v.spatial_merge_size);
    let rope = positions::cos_sin(&positions::vision_rope_angles(
        &rc,
        v.head_dim(),
        v.rope_theta,
    ));
    let segments = positions::vision_segments(grids);
    let mut deepstack = Vec::new();
    for (i, blk) in w.vision.blocks.iter().enumerate() {
        x = vision_block(&x, blk, v, &rope, &segments);
        if let Some(j) = v.deepstack_visual_indexes.iter().position(|&d| d == i) {
            deepstack.push(patch_merger(&x, &w.vision.deepstack[j]));
        }
    }
    Ok(VisionOut {
        embeds: patch_merger(&x, &w.vision.merger),
        deepstack,
        tokens: n / v.merge_unit(),
    })
}

/// `Qwen3VLTextAttention`: projections, per-head q/k RMSNorm, mRoPE, causal
/// GQA, output projection.
fn text_attention(x: &[f32], l: &TextLayer<HostTensor>, t: &TextConfig, rope: &[f32]) -> Vec<f32> {
    let eps = t.rms_norm_eps;
    let mut q = rmsnorm(&lin(x, &l.q_proj), &l.q_norm.data, eps);
    let mut k = rmsnorm(&lin(x, &l.k_proj), &l.k_norm.data, eps);
    let v = lin(x, &l.v_proj);
    rotate_rows(&mut q, t.head_dim, rope);
    rotate_rows(&mut k, t.head_dim, rope);
    let o = attend(
        &q,
        &k,
        &v,
        t.num_attention_heads,
        t.num_key_value_heads,
        t.head_dim,
        true,
    );
    lin(&o, &l.o_proj)
}

/// `Qwen3VLTextDecoderLayer`.
fn decoder_layer(x: &[f32], l: &TextLayer<HostTensor>, t: &TextConfig, rope: &[f32]) -> Vec<f32> {
    let eps = t.rms_norm_eps;
    let mut x = x.to_vec();
    let a = text_attention(&rmsnorm(&x, &l.input_layernorm.data, eps), l, t, rope);
    add(&mut x, &a);
    let h = rmsnorm(&x, &l.post_attention_layernorm.data, eps);
    let (gate, up) = (lin(&h, &l.gate_proj), lin(&h, &l.up_proj));
    let act: Vec<f32> = gate
        .iter()
        .zip(&up)
        .map(|(&g, &u)| (silu_cpu(g) as f64 * u as f64) as f32)
        .collect();
    add(&mut x, &lin(&act, &l.down_proj));
    x
}

/// Add `rows` (`[k, d]`) to the rows `at` of `x` (`[n, d]`).
fn add_rows(x: &mut [f32], d: usize, at: &[usize], rows: &[f32]) {
    for (r, &p) in at.iter().enumerate() {
        add(&mut x[p * d..(p + 1) * d], &rows[r * d..(r + 1) * d]);
    }
}

/// Token embeddings of `ids` with the vision tokens written over the
/// `<|image_pad|>` rows `at`.
fn embed_tokens(
    w: &HostWeights,
    d: usize,
    ids: &[u32],
    at: &[usize],
    vis: Option<&VisionOut>,
) -> Vec<f32> {
    let table = &w.text.embed_tokens.data;
    let mut x: Vec<f32> = ids
        .iter()
        .flat_map(|&id| {
            table[id as usize * d..(id as usize + 1) * d]
                .iter()
                .copied()
        })
        .collect();
    if let Some(vis) = vis {
        for (r, &p) in at.iter().enumerate() {
            x[p * d..(p + 1) * d].copy_from_slice(&vis.embeds[r * d..(r + 1) * d]);
        }
    }
    x
}

/// The whole model on one sequence: token `ids` (with `<|image_pad|>` runs
/// for the images of `grids`), `pixel_values` `[patches, C*T*P*P]` (empty
/// without images).
pub fn forward(
    w: &HostWeights,
    cfg: &Qwen3VlConfig,
    ids: &[u32],
    pixel_values: &[f32],
    grids: &[Grid],
) -> Result<Out> {
    forward_continued(w, cfg, (ids, &[]), pixel_values, grids)
}

/// [`forward`] on the prompt `ids.0` followed by generated ids `ids.1`:
/// these are text whatever their id (no image run), at positions the
/// prompt's largest + 1, + 2, ... on all three axes.
pub fn forward_continued(
    w: &HostWeights,
    cfg: &Qwen3VlConfig,
    (prompt, new): (&[u32], &[u32]),
    pixel_values: &[f32],
    grids: &[Grid],
) -> Result<Out> {
    let ids = &[prompt, new].concat()[..];
    let t = &cfg.text;
    if ids.is_empty() {
        return Err(Error::arg("qwen3vl forward", "ids", "no tokens"));
    }
    if let Some(i) = ids.iter().position(|&id| id as usize >= t.vocab_size) {
        return Err(Error::arg(
            "qwen3vl forward",
            "ids",
            format!(
                "token {i} is {}, outside the vocabulary of {}",
                ids[i], t.vocab_size
            ),
        ));
    }
    let mut pos = positions::rope_index(prompt, grids, cfg)?;
    let next = pos.iter().flat_map(|p| *p).max().unwrap_or(-1) + 1;
    pos.extend((0..new.len() as i64).map(|i| [next + i; 3]));
    let vis = if grids.is_empty() {
        if !pixel_values.is_empty() {
            return Err(pixel_err("pixel values given without image grids".into()));
        }
        None
    } else {
        Some(vision(w, cfg, pixel_values, grids)?)
    };
    let at = positions::image_token_positions(prompt, cfg.image_token_id);
    let d = t.hidden_size;
    let embeds = embed_tokens(w, d, ids, &at, vis.as_ref());
    let angles = positions::mrope_angles(&pos, t.head_dim, t.rope_theta, t.mrope_section);
    let rope = positions::cos_sin(&angles);
    let mut h = embeds.clone();
    let mut hidden = Vec::with_capacity(t.num_hidden_layers);
    for (l, layer) in w.text.layers.iter().enumerate() {
        h = decoder_layer(&h, layer, t, &rope);
        if l + 1 < t.num_hidden_layers {
            hidden.push(h.clone());
        }
        if let Some(f) = vis.as_ref().and_then(|v| v.deepstack.get(l)) {
            add_rows(&mut h, d, &at, f);
        }
    }
    hidden.push(rmsnorm(&h, &w.text.norm.data, t.rms_norm_eps));
    Ok(Out {
        hidden,
        embeds,
        positions: pos,
        vision: vis,
    })
}

/// Greedy generation (SPEC section 12) on the CPU: up to `n` new ids after
/// the prompt `ids`, each the argmax (lowest id of ties) of the head over
/// the last position's final norm, stopping before an id of `eos`; every
/// token reruns the whole forward on the longer sequence
/// ([`forward_continued`]: the new tokens at the largest prompt position
/// plus 1, 2, ..., as transformers' cache has them). Returns the new ids
/// and the logits of the first generated position.
pub fn generate(
    w: &HostWeights,
    cfg: &Qwen3VlConfig,
    (ids, pixel_values, grids): (&[u32], &[f32], &[Grid]),
    n: usize,
    eos: &[u32],
) -> Result<(Vec<u32>, Vec<f32>)> {
    let (d, vocab) = (cfg.text.hidden_size, cfg.text.vocab_size);
    let head = &w.text.head().data;
    let (mut new, mut first) = (Vec::new(), Vec::new());
    for i in 0..n {
        let out = forward_continued(w, cfg, (ids, &new), pixel_values, grids)?;
        let last = out
            .hidden
            .last()
            .map_or(&[][..], |h| &h[(ids.len() + new.len() - 1) * d..]);
        let logits: Vec<f32> = (0..vocab)
            .map(|v| dot(last, &head[v * d..(v + 1) * d]) as f32)
            .collect();
        let id = ewam_kernels::argmax::argmax_cpu(&logits, vocab, 1, vocab)[0];
        if i == 0 {
            first = logits;
        }
        if eos.contains(&id) {
            break;
        }
        new.push(id);
    }
    Ok((new, first))
}
