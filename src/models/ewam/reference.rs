//! The plain CPU reference of one policy call: the oracle of the GPU path.
//!
//! Storage is f32; dot products and reductions accumulate in f64. Nothing is
//! cached or fused: every step recomputes every video and action row of every
//! block (the isolated-mode condition rows come out the same each step, which
//! is what lets the GPU cache them), and attention scores are materialised
//! `[heads, queries, keys]` under the SPEC visibility table.
//!
//! One call, per sample (`hd = heads*head_dim`, `nc`/`nf` condition/future
//! video tokens, `na = 1 + chunk + registers`, `nl` valid VL tokens):
//!
//! ```text
//! VL, once:   x_0 = hidden[map[0]],  x_l = (hidden[map[l]] + z_{l-1}) / 2
//!             h = RMS(x, norm); Q,K,V = h W^T; Q,K = RMS(.); z_l = x + Attn(Q,K,V) W_o^T
//!             keep K_l, V_l [nl, hd]   (bidirectional mask: in every step's blocks instead,
//!             its rows joining the joint attention as queries and keys)
//! text, once: ctx = Lin(GELU(Lin(text)));  per block K = RMS(k(ctx)), V = v(ctx)   (cross_attn)
//! step j = 0..N-1 (sigma_v, sigma_a from flow::sigmas):
//!   x_v = [patch(cond) | patch(x_future)] [nc+nf, vdim];  t = 0 | 1000 sigma_v
//!   x_a = [state | action_embedding(x_chunk) | registers] [na, adim];  t = 1000 sigma_a
//!   e, e0 = time_embedding(t) per token
//!   block l: m = modulation + e0
//!     h = LN(x)(1 + m1) + m0;  Q,K,V = Lin(h); Q,K = RMS(.); rope (3d video, 1d action)
//!     joint attention, queries [cond | future | action (| VL_l)], keys [cond | future | action | VL_l],
//!     masked by SPEC's table (asymmetric) or not at all (bidirectional); the softmax
//!     mass of every query stream on every key source is its allocation
//!     x += m2 * Lin_o(attn);  (video) x += CrossAttn(LN_affine(x), ctx)
//!     x += m5 * FFN(LN(x)(1 + m4) + m3)
//!   v_video = unpatchify(head(x_v[future])),  v_action = head(x_a[chunk])
//!   (guided RTC) v_action -= w(sigma) W (Y - (x - sigma v_action))
//!   x_future += (sigma_{j+1} - sigma_j) v_video;  x_chunk likewise
//! phase = W2 SiLU(W1 mean(x_a after the last block of the last step))
//! ```

use crate::math::{dot, layernorm, rmsnorm};
use crate::models::ewam::call::{hidden_sources, CallOptions, Outputs, Source, Subtask};
use crate::models::ewam::flow::{self, Rtc, RtcMode};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::subtask;
use crate::models::ewam::visibility::{rows_of, visible, Mask, Query};
use crate::models::ewam::{ActionRope, Config, VlRope, Weights};
use crate::{Error, Result};
use ewam_kernels::gemm::{gelu_cpu, silu_cpu};

// ---------------------------------------------------------------------------
// Building blocks
// ---------------------------------------------------------------------------

/// `Linear(x) = x W^T + b`: x `[n, in]`, w `[out, in]`, b `[out]` -> `[n, out]`.
pub fn linear(x: &[f32], w: &[f32], b: Option<&[f32]>, out: usize) -> Vec<f32> {
    let inp = w.len() / out;
    assert_eq!(w.len(), out * inp, "linear: weight is not [out, in]");
    assert_eq!(x.len() % inp, 0, "linear: x is not [n, in]");
    let n = x.len() / inp;
    let mut y = vec![0f32; n * out];
    for i in 0..n {
        let xr = &x[i * inp..(i + 1) * inp];
        for o in 0..out {
            let mut acc = dot(xr, &w[o * inp..(o + 1) * inp]);
            if let Some(b) = b {
                acc += b[o] as f64;
            }
            y[i * out + o] = acc as f32;
        }
    }
    y
}

/// `LN(x)(1 + scale) + shift` per row; `shift`, `scale` are per-row `[n, dim]`.
pub fn modulated_layernorm(
    x: &[f32],
    dim: usize,
    eps: f64,
    shift: &[f32],
    scale: &[f32],
) -> Vec<f32> {
    let mut h = layernorm(x, dim, eps, None, None);
    for i in 0..h.len() {
        h[i] = (h[i] as f64 * (1.0 + scale[i] as f64) + shift[i] as f64) as f32;
    }
    h
}

/// `x += gate * y` elementwise (gate per row `[n, dim]`, or 1 when `None`).
pub fn add_gated(x: &mut [f32], y: &[f32], gate: Option<&[f32]>) {
    for i in 0..x.len() {
        let g = gate.map_or(1.0, |g| g[i] as f64);
        x[i] = (x[i] as f64 + g * y[i] as f64) as f32;
    }
}

/// Sinusoidal embedding `[cos(t w_0..), sin(t w_0..)]`, `w_j = 10000^(-j/half)`.
pub fn sinusoid(t: f64, freq_dim: usize) -> Vec<f32> {
    let half = freq_dim / 2;
    let mut out = vec![0f32; freq_dim];
    for j in 0..half {
        let a = t * 10000f64.powf(-(j as f64) / half as f64);
        out[j] = a.cos() as f32;
        out[half + j] = a.sin() as f32;
    }
    out
}

/// Per-token time embedding of stream `s` (`"video"` or `"action"`):
/// `e = Lin2(SiLU(Lin1(sinusoid(t))))` `[n, dim]` (feeds the heads) and
/// `e0 = Lin3(SiLU(e))` `[n, 6, dim]` (feeds block modulation).
pub fn time_embedding(
    w: &Weights,
    s: &str,
    t: &[f64],
    freq_dim: usize,
    dim: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let emb: Vec<f32> = t.iter().flat_map(|&t| sinusoid(t, freq_dim)).collect(); // [n, freq_dim]
    let h = linear(
        &emb,
        w.get(&format!("{s}.time_embedding.0.weight"))?,
        Some(w.get(&format!("{s}.time_embedding.0.bias"))?),
        dim,
    ); // [n, dim]
    let h: Vec<f32> = h.into_iter().map(silu_cpu).collect();
    let e = linear(
        &h,
        w.get(&format!("{s}.time_embedding.2.weight"))?,
        Some(w.get(&format!("{s}.time_embedding.2.bias"))?),
        dim,
    ); // [n, dim]
    let se: Vec<f32> = e.iter().map(|&v| silu_cpu(v)).collect();
    let e0 = linear(
        &se,
        w.get(&format!("{s}.time_projection.1.weight"))?,
        Some(w.get(&format!("{s}.time_projection.1.bias"))?),
        6 * dim,
    ); // [n, 6*dim]
    Ok((e, e0))
}

/// Per-token modulation `m = table [k, dim] + e0 [n, k, dim]` -> `[n, k, dim]`.
pub fn modulation(table: &[f32], e0: &[f32]) -> Vec<f32> {
    let k = table.len();
    (0..e0.len()).map(|i| table[i % k] + e0[i]).collect()
}

/// Row `r` of a `[n, k, dim]` modulation: the `[n, dim]` values `m_r`.
pub fn mod_row(m: &[f32], k: usize, dim: usize, r: usize) -> Vec<f32> {
    m.chunks_exact(k * dim)
        .flat_map(|t| t[r * dim..(r + 1) * dim].iter().copied())
        .collect()
}

/// RoPE cos/sin tables `[n, head_dim/2]` from f64 angles.
#[derive(Debug, Clone)]
pub struct Rope {
    pub half: usize,
    pub cos: Vec<f64>,
    pub sin: Vec<f64>,
}

impl Rope {
    fn from_angles(half: usize, angles: Vec<f64>) -> Rope {
        Rope {
            half,
            cos: angles.iter().map(|a| a.cos()).collect(),
            sin: angles.iter().map(|a| a.sin()).collect(),
        }
    }
}

/// `w_j = theta^(-2j/da)`, `j < da/2`.
pub fn rope_freqs(da: usize, theta: f64) -> Vec<f64> {
    (0..da / 2)
        .map(|j| theta.powf(-2.0 * j as f64 / da as f64))
        .collect()
}

/// The rope3d split of `head_dim` into (frame, row, column) real dims:
/// `dt = d - 4 floor(d/6)`, `dh = dw = 2 floor(d/6)` (128 -> 44/42/42).
pub fn rope3d_split(head_dim: usize) -> (usize, usize, usize) {
    let dh = 2 * (head_dim / 6);
    (head_dim - 2 * dh, dh, dh)
}

/// rope3d tables for `frames x rows x cols` tokens in (f, row, col) order,
/// frame indices `0..frames`.
pub fn rope3d(frames: usize, rows: usize, cols: usize, head_dim: usize, theta: f64) -> Rope {
    let (dt, dh, dw) = rope3d_split(head_dim);
    let (wt, wh, ww) = (
        rope_freqs(dt, theta),
        rope_freqs(dh, theta),
        rope_freqs(dw, theta),
    );
    let mut angles = Vec::with_capacity(frames * rows * cols * head_dim / 2);
    for f in 0..frames {
        for r in 0..rows {
            for c in 0..cols {
                angles.extend(wt.iter().map(|w| f as f64 * w));
                angles.extend(wh.iter().map(|w| r as f64 * w));
                angles.extend(ww.iter().map(|w| c as f64 * w));
            }
        }
    }
    Rope::from_angles(head_dim / 2, angles)
}

/// rope1d tables for positions `0..n`: `w_j = theta^(-2j/head_dim)`.
pub fn rope1d(n: usize, head_dim: usize, theta: f64) -> Rope {
    let w = rope_freqs(head_dim, theta);
    let angles = (0..n)
        .flat_map(|p| w.iter().map(move |w| p as f64 * w))
        .collect();
    Rope::from_angles(head_dim / 2, angles)
}

/// Rotate interleaved pairs `(x[2k], x[2k+1])` of every head of `x [n, heads*head_dim]`.
pub fn apply_rope(x: &mut [f32], heads: usize, rope: &Rope) {
    let hd = 2 * rope.half;
    for (t, row) in x.chunks_exact_mut(heads * hd).enumerate() {
        for h in 0..heads {
            for k in 0..rope.half {
                let (c, s) = (rope.cos[t * rope.half + k], rope.sin[t * rope.half + k]);
                let i = h * hd + 2 * k;
                let (a, b) = (row[i] as f64, row[i + 1] as f64);
                row[i] = (a * c - b * s) as f32;
                row[i + 1] = (a * s + b * c) as f32;
            }
        }
    }
}

/// Masked multi-head attention `softmax(Q K^T / sqrt(head_dim)) V`.
///
/// q `[nq, heads*head_dim]`, k/v `[nk, heads*head_dim]`, mask `[nq, nk]`
/// (true = visible). Returns the output `[nq, heads*head_dim]` and the
/// probabilities `[heads, nq, nk]`. A fully masked row gives output 0 and
/// probabilities 0.
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    heads: usize,
    head_dim: usize,
    mask: &[bool],
) -> (Vec<f32>, Vec<f64>) {
    let w = heads * head_dim;
    let (nq, nk) = (q.len() / w, k.len() / w);
    assert_eq!(mask.len(), nq * nk, "attention: mask is not [nq, nk]");
    let scale = 1.0 / (head_dim as f64).sqrt();
    let mut out = vec![0f32; nq * w];
    let mut probs = vec![0f64; heads * nq * nk];
    for h in 0..heads {
        let hs = h * head_dim..(h + 1) * head_dim;
        for i in 0..nq {
            let qi = &q[i * w..(i + 1) * w][hs.clone()];
            let p = &mut probs[(h * nq + i) * nk..(h * nq + i + 1) * nk];
            let mut max = f64::NEG_INFINITY;
            for j in 0..nk {
                if mask[i * nk + j] {
                    p[j] = dot(qi, &k[j * w..(j + 1) * w][hs.clone()]) * scale;
                    max = max.max(p[j]);
                }
            }
            if max == f64::NEG_INFINITY {
                continue; // nothing visible
            }
            let mut sum = 0.0;
            for j in 0..nk {
                p[j] = if mask[i * nk + j] {
                    (p[j] - max).exp()
                } else {
                    0.0
                };
                sum += p[j];
            }
            let mut o = vec![0f64; head_dim];
            for j in 0..nk {
                p[j] /= sum;
                if p[j] != 0.0 {
                    let vj = &v[j * w..(j + 1) * w][hs.clone()];
                    for d in 0..head_dim {
                        o[d] += p[j] * vj[d] as f64;
                    }
                }
            }
            for d in 0..head_dim {
                out[i * w + h * head_dim + d] = o[d] as f32;
            }
        }
    }
    (out, probs)
}

/// Video tokens from a latent `[C, F, H, W]`: `[tokens, C*pt*ph*pw]`,
/// tokens in (f, row, col) order, features in (c, p, q, r) order.
pub fn patchify(
    lat: &[f32],
    c: usize,
    f: usize,
    h: usize,
    w: usize,
    patch: [usize; 3],
) -> Vec<f32> {
    let [pt, ph, pw] = patch;
    let (gf, gh, gw) = (f / pt, h / ph, w / pw);
    let mut out = Vec::with_capacity(lat.len());
    for tf in 0..gf {
        for r in 0..gh {
            for col in 0..gw {
                for ch in 0..c {
                    for p in 0..pt {
                        for q in 0..ph {
                            for s in 0..pw {
                                let (fi, hi, wi) = (tf * pt + p, r * ph + q, col * pw + s);
                                out.push(lat[((ch * f + fi) * h + hi) * w + wi]);
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// Inverse of the video head layout: `v [tokens, pt*ph*pw*C]` in
/// (p, q, r, c) order -> `out[c, f*pt+p, row*ph+q, col*pw+r]` `[C, F, H, W]`.
pub fn unpatchify(
    v: &[f32],
    c: usize,
    f: usize,
    h: usize,
    w: usize,
    patch: [usize; 3],
) -> Vec<f32> {
    let [pt, ph, pw] = patch;
    let (gf, gh, gw) = (f / pt, h / ph, w / pw);
    let mut out = vec![0f32; c * f * h * w];
    let feat = pt * ph * pw * c;
    for tf in 0..gf {
        for r in 0..gh {
            for col in 0..gw {
                let tok = (tf * gh + r) * gw + col;
                for p in 0..pt {
                    for q in 0..ph {
                        for s in 0..pw {
                            for ch in 0..c {
                                let i = tok * feat + ((p * ph + q) * pw + s) * c + ch;
                                let (fi, hi, wi) = (tf * pt + p, r * ph + q, col * pw + s);
                                out[((ch * f + fi) * h + hi) * w + wi] = v[i];
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------
// The model
// ---------------------------------------------------------------------------

/// Per-layer K and V `[n, hd]` of a key source computed once per call.
type LayerKv = Vec<(Vec<f32>, Vec<f32>)>;

/// One sample's outputs.
struct SampleOut {
    /// `[chunk, action_dim]`
    action: Vec<f32>,
    /// `[C, future_frames, H, W]`
    future_latent: Vec<f32>,
    phase: f32,
    /// `[steps, layers, 5]` (the action queries)
    allocation: Vec<f32>,
    /// `[steps, layers, 4, 5]` (every query stream, [`Query::TELEMETRY`] order)
    allocation_queries: Vec<f32>,
    /// The subtask decoder's output (post-trained models).
    subtask: Option<subtask::Decoded>,
}

/// Query streams in the allocation: `[4, 5]` per layer.
const QUERY_ROWS: usize = Query::TELEMETRY.len();

/// The softmax mass of query rows `rows` on each key source, summed over
/// them and the heads, normalised to sum 1 (all 0 when nothing was seen).
fn allocation_of(
    probs: &[f64],
    (heads, nq, nk): (usize, usize, usize),
    rows: std::ops::Range<usize>,
    key_src: &[Source],
) -> [f32; 5] {
    let mut mass = [0f64; 5];
    for h in 0..heads {
        for i in rows.clone() {
            let row = &probs[(h * nq + i) * nk..(h * nq + i + 1) * nk];
            for (j, &p) in row.iter().enumerate() {
                mass[key_src[j].index()] += p;
            }
        }
    }
    let total: f64 = mass.iter().sum();
    let mut out = [0f32; 5];
    if total > 0.0 {
        for (o, m) in out.iter_mut().zip(mass) {
            *o = (m / total) as f32;
        }
    }
    out
}

/// The VL stream as the blocks read it.
enum VlRows<'s> {
    /// Asymmetric mask: computed once per call; per-layer K/V `[nl, hd]`
    /// and the VL queries' allocation `[layers, 5]`; the final state
    /// `z_{layers-1}` `[nl, vl.dim]` (the subtask decoder's memory).
    Cached {
        kv: LayerKv,
        allocation: Vec<f32>,
        z: Vec<f32>,
    },
    /// Bidirectional mask: recomputed in every step, its rows in the joint
    /// attention; the sample's `hidden [source_layers, n_tokens, vl.dim]`.
    Live { hidden: &'s [f32], n_tokens: usize },
}

struct Model<'a> {
    w: &'a Weights,
    cfg: &'a Config,
    /// rope3d over condition then future frames `[nc+nf, head_dim/2]`.
    rope_video: Rope,
    rope_action: Option<Rope>,
    nc: usize,
    nf: usize,
    na: usize,
}

impl<'a> Model<'a> {
    fn new(w: &'a Weights) -> Model<'a> {
        let cfg = &w.config;
        let (gh, gw) = cfg.grid();
        let frames = cfg.cond_token_frames() + cfg.future_token_frames();
        Model {
            w,
            cfg,
            rope_video: rope3d(frames, gh, gw, cfg.head_dim, cfg.rope_theta),
            rope_action: match cfg.action.rope {
                ActionRope::OneD => Some(rope1d(cfg.action_tokens(), cfg.head_dim, cfg.rope_theta)),
                ActionRope::None => None,
            },
            nc: cfg.cond_tokens(),
            nf: cfg.future_tokens(),
            na: cfg.action_tokens(),
        }
    }

    fn t(&self, name: &str) -> Result<&'a [f32]> {
        self.w.get(name)
    }

    /// `{p}.weight`, `{p}.bias` as a linear layer.
    fn lin(&self, p: &str, x: &[f32], out: usize) -> Result<Vec<f32>> {
        Ok(linear(
            x,
            self.t(&format!("{p}.weight"))?,
            Some(self.t(&format!("{p}.bias"))?),
            out,
        ))
    }

    /// Q, K, V `[n, hd]` of a video/action stream: biased projections,
    /// RMS norms over the full hd vector, then rope on Q and K.
    fn qkv(&self, p: &str, h: &[f32], rope: Option<&Rope>) -> Result<[Vec<f32>; 3]> {
        let (hd, eps) = (self.cfg.hd(), self.cfg.eps);
        let mut q = rmsnorm(
            &self.lin(&format!("{p}.q"), h, hd)?,
            self.t(&format!("{p}.norm_q.weight"))?,
            eps,
        );
        let mut k = rmsnorm(
            &self.lin(&format!("{p}.k"), h, hd)?,
            self.t(&format!("{p}.norm_k.weight"))?,
            eps,
        );
        let v = self.lin(&format!("{p}.v"), h, hd)?;
        if let Some(r) = rope {
            apply_rope(&mut q, self.cfg.heads, r);
            apply_rope(&mut k, self.cfg.heads, r);
        }
        Ok([q, k, v])
    }

    /// The VL stream's input to block `l`: `x_0 = hidden[map[0]]`, else
    /// `(hidden[map[l]] + z_{l-1}) / 2`, over the `nl` valid tokens.
    fn vl_input(
        &self,
        (hidden, n_tokens): (&[f32], usize),
        nl: usize,
        l: usize,
        z: &[f32],
    ) -> Vec<f32> {
        let d = self.cfg.vl.dim;
        let src = self.cfg.vl.layer_map[l];
        let q_src = &hidden[src * n_tokens * d..(src * n_tokens + nl) * d]; // [nl, vl.dim]
        if l == 0 {
            return q_src.to_vec();
        }
        q_src
            .iter()
            .zip(z)
            .map(|(&a, &b)| ((a as f64 + b as f64) / 2.0) as f32)
            .collect()
    }

    /// Q, K, V `[nl, hd]` of VL block `l` from its input `x`: `h = RMS(x)`,
    /// unbiased projections, RMS norms, then rope (when configured).
    fn vl_qkv(&self, l: usize, x: &[f32]) -> Result<[Vec<f32>; 3]> {
        let cfg = self.cfg;
        let (hd, eps) = (cfg.hd(), cfg.eps);
        let p = format!("vl.blocks.{l}");
        let h = rmsnorm(x, self.t(&format!("{p}.norm.weight"))?, eps);
        let a = format!("{p}.self_attn");
        let mut q = rmsnorm(
            &linear(&h, self.t(&format!("{a}.q.weight"))?, None, hd),
            self.t(&format!("{a}.norm_q.weight"))?,
            eps,
        );
        let mut k = rmsnorm(
            &linear(&h, self.t(&format!("{a}.k.weight"))?, None, hd),
            self.t(&format!("{a}.norm_k.weight"))?,
            eps,
        );
        let v = linear(&h, self.t(&format!("{a}.v.weight"))?, None, hd);
        if cfg.vl.rope == VlRope::OneD {
            let rope = rope1d(x.len() / cfg.vl.dim, cfg.head_dim, cfg.rope_theta);
            apply_rope(&mut q, cfg.heads, &rope);
            apply_rope(&mut k, cfg.heads, &rope);
        }
        Ok([q, k, v])
    }

    /// `z_l = x + attn W_o^T` of VL block `l`.
    fn vl_output(&self, l: usize, x: &[f32], attn: &[f32]) -> Result<Vec<f32>> {
        let w = self.t(&format!("vl.blocks.{l}.self_attn.o.weight"))?;
        let mut z = x.to_vec();
        add_gated(&mut z, &linear(attn, w, None, self.cfg.vl.dim), None);
        Ok(z)
    }

    /// VL stream of one sample (once per call, asymmetric mask): per-layer
    /// K, V `[nl, hd]` of the `nl` valid tokens and the VL queries'
    /// allocation `[layers, 5]`. Only valid tokens run as queries (decision 6).
    fn vl_stream(
        &self,
        hidden: &[f32],
        n_tokens: usize,
        vl_src: &[Source],
    ) -> Result<VlRows<'static>> {
        let cfg = self.cfg;
        let nl = vl_src.len();
        let mut kv = Vec::with_capacity(cfg.layers);
        let mut allocation = Vec::with_capacity(cfg.layers * 5);
        let mut z: Vec<f32> = Vec::new(); // [nl, vl.dim]
        for l in 0..cfg.layers {
            let x = self.vl_input((hidden, n_tokens), nl, l, &z);
            let [q, k, v] = self.vl_qkv(l, &x)?;
            let (o, probs) = attention(&q, &k, &v, cfg.heads, cfg.head_dim, &vec![true; nl * nl]);
            allocation.extend(allocation_of(&probs, (cfg.heads, nl, nl), 0..nl, vl_src));
            z = self.vl_output(l, &x, &o)?;
            kv.push((k, v));
        }
        Ok(VlRows::Cached { kv, allocation, z })
    }

    /// Cross-attention K, V per block of one sample's text context `[Lt, text_dim]`.
    fn cross_kv(&self, text: &[f32]) -> Result<LayerKv> {
        let cfg = self.cfg;
        let (dim, hd) = (cfg.video.dim, cfg.hd());
        let h: Vec<f32> = self
            .lin("video.text_embedding.0", text, dim)?
            .into_iter()
            .map(gelu_cpu)
            .collect();
        let ctx = self.lin("video.text_embedding.2", &h, dim)?; // [Lt, dim]
        let mut kv = Vec::with_capacity(cfg.layers);
        for l in 0..cfg.layers {
            let p = format!("video.blocks.{l}.cross_attn");
            let k = rmsnorm(
                &self.lin(&format!("{p}.k"), &ctx, hd)?,
                self.t(&format!("{p}.norm_k.weight"))?,
                cfg.eps,
            );
            let v = self.lin(&format!("{p}.v"), &ctx, hd)?;
            kv.push((k, v));
        }
        Ok(kv)
    }

    /// `CrossAttn(LN_affine(x), ctx)` of block `l` for video rows `x [n, dim]`.
    fn cross_attention(&self, l: usize, x: &[f32], kv: &(Vec<f32>, Vec<f32>)) -> Result<Vec<f32>> {
        let cfg = self.cfg;
        let (dim, hd) = (cfg.video.dim, cfg.hd());
        let p = format!("video.blocks.{l}");
        let h = layernorm(
            x,
            dim,
            cfg.eps,
            Some(self.t(&format!("{p}.norm3.weight"))?),
            Some(self.t(&format!("{p}.norm3.bias"))?),
        );
        let q = rmsnorm(
            &self.lin(&format!("{p}.cross_attn.q"), &h, hd)?,
            self.t(&format!("{p}.cross_attn.norm_q.weight"))?,
            cfg.eps,
        );
        let n = x.len() / dim;
        let nk = kv.0.len() / hd;
        let (o, _) = attention(
            &q,
            &kv.0,
            &kv.1,
            cfg.heads,
            cfg.head_dim,
            &vec![true; n * nk],
        );
        self.lin(&format!("{p}.cross_attn.o"), &o, dim)
    }

    /// `m5 * FFN(LN(x)(1 + m4) + m3)` added to `x [n, dim]` of stream block `p`.
    fn ffn(&self, p: &str, x: &mut [f32], m: &[f32], dim: usize, ffn_dim: usize) -> Result<()> {
        let h = modulated_layernorm(
            x,
            dim,
            self.cfg.eps,
            &mod_row(m, 6, dim, 3),
            &mod_row(m, 6, dim, 4),
        );
        let h: Vec<f32> = self
            .lin(&format!("{p}.ffn.0"), &h, ffn_dim)?
            .into_iter()
            .map(gelu_cpu)
            .collect();
        let y = self.lin(&format!("{p}.ffn.2"), &h, dim)?;
        add_gated(x, &y, Some(&mod_row(m, 6, dim, 5)));
        Ok(())
    }

    /// `Lin(LN(x)(1 + scale) + shift)` with `(shift, scale) = head.modulation + e`.
    fn head(&self, s: &str, x: &[f32], e: &[f32], dim: usize, out: usize) -> Result<Vec<f32>> {
        let table = self.t(&format!("{s}.head.modulation"))?; // [2, dim]: shift, scale
        let n = x.len() / dim;
        let mut shift = vec![0f32; n * dim]; // [n, dim]
        let mut scale = vec![0f32; n * dim]; // [n, dim]
        for t in 0..n {
            for i in 0..dim {
                shift[t * dim + i] = table[i] + e[t * dim + i];
                scale[t * dim + i] = table[dim + i] + e[t * dim + i];
            }
        }
        let h = modulated_layernorm(x, dim, self.cfg.eps, &shift, &scale);
        self.lin(&format!("{s}.head.head"), &h, out)
    }

    /// One pass through all blocks for one sample.
    ///
    /// xv `[nc+nf, vdim]`, e0v `[nc+nf, 6, vdim]`, xa `[na, adim]`, e0a `[na, 6, adim]`;
    /// `vl` the VL stream (cached K/V, or live rows) with `vl_src` the source of each
    /// valid VL token; returns the allocation `[layers, 4, 5]` of every query stream
    /// and (live VL rows) the VL stream's final state `[nl, vl.dim]`.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        xv: &mut [f32],
        e0v: &[f32],
        xa: &mut [f32],
        e0a: &[f32],
        vl: &VlRows<'_>,
        vl_src: &[Source],
        cross: Option<&LayerKv>,
        opts: &CallOptions,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let cfg = self.cfg;
        let (vdim, adim, hd) = (cfg.video.dim, cfg.action.dim, cfg.hd());
        let (nc, nf, na, nl) = (self.nc, self.nf, self.na, vl_src.len());
        let nv = nc + nf;
        let live = matches!(vl, VlRows::Live { .. });
        let n_av = nv + na; // video and action query rows
        let nq = n_av + if live { nl } else { 0 };
        let nk = n_av + nl;
        // Source of every key column: [cond | future | action | VL].
        let key_src: Vec<Source> = std::iter::repeat_n(Source::Condition, nc)
            .chain(std::iter::repeat_n(Source::Future, nf))
            .chain(std::iter::repeat_n(Source::Action, na))
            .chain(vl_src.iter().copied())
            .collect();
        let query_rows = [
            (Query::Condition, 0..nc),
            (Query::Future, nc..nv),
            (Query::Action, nv..n_av),
            (Query::Vl, n_av..nq),
        ];
        let query_of = |i: usize| query_rows.iter().find(|(_, r)| r.contains(&i)).unwrap().0;
        let table = Mask::of(cfg);
        let mut alloc = vec![0f32; cfg.layers * QUERY_ROWS * 5];
        let mut z_vl: Vec<f32> = Vec::new(); // [nl, vl.dim], live VL rows only

        for l in 0..cfg.layers {
            // ---- video pre-attention ----
            let pv = format!("video.blocks.{l}");
            let mv = modulation(self.t(&format!("{pv}.modulation"))?, e0v); // [nv, 6, vdim]
            let hv = modulated_layernorm(
                xv,
                vdim,
                cfg.eps,
                &mod_row(&mv, 6, vdim, 0),
                &mod_row(&mv, 6, vdim, 1),
            );
            let [qv, kv, vv] = self.qkv(&format!("{pv}.self_attn"), &hv, Some(&self.rope_video))?; // [nv, hd]

            // ---- action pre-attention ----
            let pa = format!("action.blocks.{l}");
            let ma = modulation(self.t(&format!("{pa}.modulation"))?, e0a); // [na, 6, adim]
            let ha = modulated_layernorm(
                xa,
                adim,
                cfg.eps,
                &mod_row(&ma, 6, adim, 0),
                &mod_row(&ma, 6, adim, 1),
            );
            let [qa, ka, va] =
                self.qkv(&format!("{pa}.self_attn"), &ha, self.rope_action.as_ref())?; // [na, hd]

            // ---- VL: this step's rows (bidirectional) or the call's cache ----
            let (x_vl, [q_vl, k_vl, v_vl]) = match vl {
                VlRows::Live { hidden, n_tokens } => {
                    let x = self.vl_input((hidden, *n_tokens), nl, l, &z_vl);
                    let qkv = self.vl_qkv(l, &x)?;
                    (x, qkv)
                }
                VlRows::Cached { kv, .. } => {
                    (Vec::new(), [Vec::new(), kv[l].0.clone(), kv[l].1.clone()])
                }
            };

            // ---- joint masked attention ----
            let q = [qv, qa, q_vl].concat(); // [nq, hd]
            let k = [kv, ka, k_vl].concat(); // [nk, hd]
            let v = [vv, va, v_vl].concat(); // [nk, hd]
            let hidden = hidden_sources(&opts.interventions, l);
            let mut mask = vec![false; nq * nk]; // [nq, nk]
            for i in 0..nq {
                let qg = query_of(i);
                for (j, &s) in key_src.iter().enumerate() {
                    mask[i * nk + j] =
                        visible(qg, s, table) && !(qg == Query::Action && hidden[s.index()]);
                }
            }
            let (o, probs) = attention(&q, &k, &v, cfg.heads, cfg.head_dim, &mask); // [nq, hd], [heads, nq, nk]

            // ---- allocation of every query stream (SPEC 8) ----
            for (query, rows) in &query_rows {
                let a = match vl {
                    VlRows::Cached { allocation, .. } if *query == Query::Vl => {
                        allocation[l * 5..(l + 1) * 5].try_into().unwrap()
                    }
                    _ => allocation_of(&probs, (cfg.heads, nq, nk), rows.clone(), &key_src),
                };
                let o = (l * QUERY_ROWS + query.telemetry_row()) * 5;
                alloc[o..o + 5].copy_from_slice(&a);
            }

            // ---- VL: residual ----
            if live {
                z_vl = self.vl_output(l, &x_vl, &o[n_av * hd..])?;
            }

            // ---- video: residual, cross-attention, FFN ----
            let ov = self.lin(&format!("{pv}.self_attn.o"), &o[..nv * hd], vdim)?;
            add_gated(xv, &ov, Some(&mod_row(&mv, 6, vdim, 2)));
            if let Some(cross) = cross {
                let c = self.cross_attention(l, xv, &cross[l])?;
                add_gated(xv, &c, None);
            }
            self.ffn(&pv, xv, &mv, vdim, cfg.video.ffn_dim)?;

            // ---- action: residual, FFN ----
            let oa = self.lin(&format!("{pa}.self_attn.o"), &o[nv * hd..n_av * hd], adim)?;
            add_gated(xa, &oa, Some(&mod_row(&ma, 6, adim, 2)));
            self.ffn(&pa, xa, &ma, adim, cfg.action.ffn_dim)?;
        }
        Ok((alloc, z_vl))
    }

    /// One sample's policy call.
    fn sample(&self, inputs: &Inputs, b: usize, opts: &CallOptions) -> Result<SampleOut> {
        let cfg = self.cfg;
        let ctx = self.sample_context(inputs, b, opts)?;

        // ---- flow state ----
        let mut x_video = inputs.video_noise_of(cfg, b).to_vec(); // [C, F, H, W]
        let mut x_action = inputs.action_noise_of(cfg, b).to_vec(); // [chunk, action_dim]
        let sig_v = flow::sigmas(opts.steps, cfg.video.shift);
        let sig_a = flow::sigmas(opts.steps, cfg.action.shift);

        let mut allocs = Vec::with_capacity(opts.steps * cfg.layers * QUERY_ROWS * 5);
        let (mut xa_last, mut zvl_last) = (Vec::new(), Vec::new());
        for j in 0..opts.steps {
            let (alloc, xa, zvl) = self.step(
                &ctx,
                opts,
                &mut x_video,
                &mut x_action,
                (sig_v[j], sig_v[j + 1]),
                (sig_a[j], sig_a[j + 1]),
            )?;
            allocs.extend(alloc);
            (xa_last, zvl_last) = (xa, zvl);
        }
        ctx.pin_prefix(&mut x_action, cfg.action.action_dim);

        let phase = self.phase(&xa_last)?;
        let subtask = match (&cfg.subtask, &ctx.vl) {
            (None, _) => None,
            (Some(_), VlRows::Cached { z, .. }) => Some(subtask::decode(self.w, &xa_last, z)?),
            (Some(_), VlRows::Live { .. }) => Some(subtask::decode(self.w, &xa_last, &zvl_last)?),
        };
        let allocation = rows_of(&allocs, Query::Action);
        Ok(SampleOut {
            action: x_action,
            future_latent: x_video,
            phase,
            allocation,
            allocation_queries: allocs,
            subtask,
        })
    }

    /// What every step of sample `b` shares: the VL stream (computed once
    /// under the asymmetric mask) and text context, the fixed tokens and the
    /// sample's RTC inputs.
    fn sample_context<'s>(
        &'s self,
        inputs: &'s Inputs,
        b: usize,
        opts: &'s CallOptions,
    ) -> Result<SampleContext<'s>> {
        let cfg = self.cfg;
        let v = &cfg.video;
        let a = &cfg.action;
        let (vdim, adim) = (v.dim, a.dim);
        let (chunk, ad) = (a.chunk, a.action_dim);

        // ---- VL (once, asymmetric mask) ----
        let nl = inputs.vl_lengths[b];
        let vl_src: Vec<Source> = inputs.image_mask_of(b)[..nl]
            .iter()
            .map(|&m| {
                if m == 1 {
                    Source::VlImage
                } else {
                    Source::VlText
                }
            })
            .collect();
        let (hidden, n_tokens) = (inputs.vl_hidden_of(cfg, b), inputs.vl_tokens);
        let vl = if cfg.bidirectional() {
            VlRows::Live { hidden, n_tokens }
        } else {
            self.vl_stream(hidden, n_tokens, &vl_src)?
        };

        // ---- text context (once) ----
        let cross = if v.cross_attn {
            Some(self.cross_kv(inputs.text_context_of(cfg, b))?)
        } else {
            None
        };

        // ---- fixed tokens ----
        let (c, h, wd) = (v.latent_channels, v.latent_height, v.latent_width);
        let pe_w = self.t("video.patch_embedding.weight")?; // [vdim, C*pt*ph*pw]
        let pe_b = self.t("video.patch_embedding.bias")?;
        let x_cond = linear(
            &patchify(
                inputs.cond_latent_of(cfg, b),
                c,
                v.cond_frames,
                h,
                wd,
                v.patch,
            ),
            pe_w,
            Some(pe_b),
            vdim,
        ); // [nc, vdim]
        let state_tok = self.lin("action.state_embedding", inputs.state_of(cfg, b), adim)?; // [1, adim]
        let registers = self.t("action.registers")?; // [registers, adim]

        // ---- RTC ----
        let rtc = match (&opts.rtc, &inputs.rtc) {
            (None, _) => None,
            (Some(r), Some(ri)) => {
                let d = ri.delay[b];
                let prefix = &ri.prefix[b * chunk * ad..(b + 1) * chunk * ad];
                Some((r, d, prefix, flow::rtc_prefix_weights(chunk, r.horizon, d)))
            }
            (Some(_), None) => return Err(missing_rtc_inputs()),
        };
        Ok(SampleContext {
            vl,
            vl_src,
            cross,
            pe_w,
            pe_b,
            x_cond,
            state_tok,
            registers,
            rtc,
        })
    }

    /// One Euler step of both flows, from sigmas `sig_v.0`/`sig_a.0` to
    /// `sig_v.1`/`sig_a.1`: embed the tokens, run the blocks and the heads,
    /// apply RTC and update `x_video` and `x_action` in place. Returns the
    /// step's allocation `[layers, 4, 5]`, the action stream `[na, adim]`
    /// after the last block and (live VL rows) the VL stream's final state.
    fn step(
        &self,
        ctx: &SampleContext<'_>,
        opts: &CallOptions,
        x_video: &mut [f32],
        x_action: &mut [f32],
        sig_v: (f64, f64),
        sig_a: (f64, f64),
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let cfg = self.cfg;
        let v = &cfg.video;
        let a = &cfg.action;
        let (vdim, adim) = (v.dim, a.dim);
        let (sv, sa) = (sig_v.0, sig_a.0);
        ctx.pin_prefix(x_action, a.action_dim);

        // per-token timesteps: condition t = 0, future 1000 sigma_v; action 1000 sigma_a
        let mut tv = vec![0.0; self.nc];
        tv.extend(std::iter::repeat_n(flow::timestep(sv), self.nf));
        let mut ta = vec![flow::timestep(sa); self.na];
        if let Some((r, d, _, _)) = &ctx.rtc {
            if r.mode == RtcMode::Inpaint {
                ta[1..1 + d].fill(0.0); // pinned chunk tokens are clean
            }
        }
        let (ev, e0v) = time_embedding(self.w, "video", &tv, v.freq_dim, vdim)?; // [nv, vdim], [nv, 6, vdim]
        let (ea, e0a) = time_embedding(self.w, "action", &ta, a.freq_dim, adim)?; // [na, adim], [na, 6, adim]

        let (c, fv, h, wd) = (
            v.latent_channels,
            v.future_frames,
            v.latent_height,
            v.latent_width,
        );
        let x_fut = linear(
            &patchify(x_video, c, fv, h, wd, v.patch),
            ctx.pe_w,
            Some(ctx.pe_b),
            vdim,
        ); // [nf, vdim]
        let mut xv = [ctx.x_cond.clone(), x_fut].concat(); // [nv, vdim]
        let act_tok = self.lin("action.action_embedding", x_action, adim)?; // [chunk, adim]
        let mut xa = [ctx.state_tok.clone(), act_tok, ctx.registers.to_vec()].concat(); // [na, adim]

        let (alloc, zvl) = self.forward(
            &mut xv,
            &e0v,
            &mut xa,
            &e0a,
            &ctx.vl,
            &ctx.vl_src,
            ctx.cross.as_ref(),
            opts,
        )?;
        let (v_video, mut v_action) = self.velocities(&xv, &ev, &xa, &ea)?;

        if let Some((r, _, y, wrows)) = &ctx.rtc {
            if r.mode == RtcMode::Guided {
                flow::rtc_guide(&mut v_action, x_action, y, wrows, a.action_dim, sa, r.beta);
            }
        }
        flow::euler_step(x_video, &v_video, sv, sig_v.1);
        flow::euler_step(x_action, &v_action, sa, sig_a.1);
        Ok((alloc, xa, zvl))
    }

    /// The heads after the last block: the video velocity `[C, F, H, W]` from
    /// the future tokens and the action velocity `[chunk, action_dim]` from
    /// the chunk tokens (`xv`, `ev` `[nv, vdim]`; `xa`, `ea` `[na, adim]`).
    fn velocities(
        &self,
        xv: &[f32],
        ev: &[f32],
        xa: &[f32],
        ea: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let cfg = self.cfg;
        let v = &cfg.video;
        let a = &cfg.action;
        let (vdim, adim) = (v.dim, a.dim);
        let (nc, chunk, ad) = (self.nc, a.chunk, a.action_dim);
        let (c, fv, h, wd) = (
            v.latent_channels,
            v.future_frames,
            v.latent_height,
            v.latent_width,
        );
        let vh = self.head(
            "video",
            &xv[nc * vdim..],
            &ev[nc * vdim..],
            vdim,
            cfg.patch_features(),
        )?; // [nf, P]
        let v_video = unpatchify(&vh, c, fv, h, wd, v.patch); // [C, F, H, W]
        let v_action = self.head(
            "action",
            &xa[adim..(1 + chunk) * adim],
            &ea[adim..(1 + chunk) * adim],
            adim,
            ad,
        )?; // [chunk, ad]
        Ok((v_video, v_action))
    }

    /// The phase head on the mean of the action stream `xa_last` `[na, adim]`
    /// (after the last block of the last step); 0 without a phase head.
    fn phase(&self, xa_last: &[f32]) -> Result<f32> {
        let a = &self.cfg.action;
        let (adim, na) = (a.dim, self.na);
        if a.phase_head_dim == 0 {
            return Ok(0.0);
        }
        let mut mean = vec![0f32; adim];
        for (i, m) in mean.iter_mut().enumerate() {
            *m = ((0..na).map(|t| xa_last[t * adim + i] as f64).sum::<f64>() / na as f64) as f32;
        }
        let hph: Vec<f32> = self
            .lin("action.phase_head.0", &mean, a.phase_head_dim)?
            .into_iter()
            .map(silu_cpu)
            .collect();
        Ok(self.lin("action.phase_head.2", &hph, 1)?[0])
    }
}

/// What every step of one sample reads ([`Model::sample_context`]).
struct SampleContext<'s> {
    /// The VL stream: per-layer K/V `[nl, hd]`, or its hidden states.
    vl: VlRows<'s>,
    /// The source of each VL key `[nl]` (image or text).
    vl_src: Vec<Source>,
    /// Per-layer text K/V (cross-attention models only).
    cross: Option<LayerKv>,
    /// Patch embedding `[vdim, C*pt*ph*pw]` and its bias `[vdim]`.
    pe_w: &'s [f32],
    pe_b: &'s [f32],
    /// The condition tokens `[nc, vdim]`.
    x_cond: Vec<f32>,
    /// The state token `[1, adim]`.
    state_tok: Vec<f32>,
    /// The register tokens `[registers, adim]`.
    registers: &'s [f32],
    /// RTC: the options, the delay d, the prefix `[chunk, action_dim]` and
    /// its soft-mask weights `[chunk]`.
    rtc: Option<(&'s Rtc, usize, &'s [f32], Vec<f64>)>,
}

impl SampleContext<'_> {
    /// Inpainting RTC: set the first d rows of `x_action` `[chunk, ad]` to
    /// the prefix (no-op otherwise).
    fn pin_prefix(&self, x_action: &mut [f32], ad: usize) {
        if let Some((r, d, y, _)) = &self.rtc {
            if r.mode == RtcMode::Inpaint {
                x_action[..d * ad].copy_from_slice(&y[..d * ad]);
            }
        }
    }
}

fn missing_rtc_inputs() -> Error {
    Error::arg(
        "call",
        "--rtc",
        "real-time chunking needs `rtc.prefix` and `rtc.delay` in the inputs",
    )
}

/// One policy call on the CPU: the plain reference of SPEC sections 4-8.
pub fn policy_call(w: &Weights, inputs: &Inputs, opts: &CallOptions) -> Result<Outputs> {
    let cfg = &w.config;
    opts.validate(cfg)?;
    inputs.check(cfg)?;
    if opts.capture.is_some() || opts.inject.is_some() {
        return Err(Error::arg(
            "call",
            "--capture/--inject",
            "K/V capture and injection run on the GPU executor only",
        ));
    }
    if opts.rtc.is_some() && inputs.rtc.is_none() {
        return Err(missing_rtc_inputs());
    }
    let model = Model::new(w);
    let mut out = Outputs {
        batch: inputs.batch,
        steps: opts.steps,
        action: Vec::with_capacity(inputs.batch * cfg.chunk_len()),
        future_latent: Vec::with_capacity(inputs.batch * cfg.future_latent_len()),
        phase: Vec::with_capacity(inputs.batch),
        allocation: opts.telemetry.then(Vec::new),
        allocation_queries: opts.telemetry.then(Vec::new),
        captured: None,
        subtask: cfg.subtask.as_ref().map(|_| Subtask::default()),
    };
    for b in 0..inputs.batch {
        let s = model.sample(inputs, b, opts)?;
        out.action.extend(s.action);
        out.future_latent.extend(s.future_latent);
        out.phase.push(s.phase);
        if let Some(a) = &mut out.allocation {
            a.extend(s.allocation);
        }
        if let Some(a) = &mut out.allocation_queries {
            a.extend(s.allocation_queries);
        }
        if let (Some(o), Some(d)) = (&mut out.subtask, s.subtask) {
            o.tokens.extend(d.tokens);
            o.length.push(d.length as i32);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patchify_and_unpatchify_are_inverse_layouts() {
        // With C = 1 and the head's (p, q, r, c) order equal to (c, p, q, r),
        // unpatchify(patchify(x)) == x.
        let (c, f, h, w) = (1, 2, 4, 6);
        let x: Vec<f32> = (0..c * f * h * w).map(|i| i as f32).collect();
        let p = patchify(&x, c, f, h, w, [1, 2, 2]);
        assert_eq!(&p[..4], &[0.0, 1.0, 6.0, 7.0]); // token (0,0,0): rows 0-1, cols 0-1
        assert_eq!(unpatchify(&p, c, f, h, w, [1, 2, 2]), x);
    }

    #[test]
    fn rope3d_split_matches_the_spec() {
        assert_eq!(rope3d_split(128), (44, 42, 42));
        assert_eq!(rope3d_split(32), (12, 10, 10));
        assert_eq!(rope3d_split(64), (24, 20, 20));
    }

    #[test]
    fn rope_rotates_pairs_and_keeps_norms() {
        let r = rope1d(3, 4, 10000.0);
        let mut x = [1.0f32, 0.0, 0.0, 1.0].repeat(3);
        apply_rope(&mut x, 1, &r);
        // position 0 unchanged; position 1 pair 0 rotated by 1 rad
        assert_eq!(&x[..4], &[1.0, 0.0, 0.0, 1.0]);
        assert!((x[4] - 1f32.cos()).abs() < 1e-7 && (x[5] - 1f32.sin()).abs() < 1e-7);
        for t in 0..3 {
            let n: f32 = x[t * 4..t * 4 + 4].iter().map(|v| v * v).sum();
            assert!((n - 2.0).abs() < 1e-6);
        }
    }

    #[test]
    fn attention_renormalises_over_visible_keys_and_zeroes_empty_rows() {
        let q = vec![1.0f32, 0.0];
        let k = vec![1.0f32, 0.0, 0.0, 1.0, 5.0, 5.0];
        let v = vec![1.0f32, 0.0, 0.0, 1.0, 9.0, 9.0];
        let (o, p) = attention(&q, &k, &v, 1, 2, &[true, true, false]);
        assert_eq!(p[2], 0.0);
        assert!((p[0] + p[1] - 1.0).abs() < 1e-12);
        assert!((o[0] as f64 - p[0]).abs() < 1e-7 && (o[1] as f64 - p[1]).abs() < 1e-7);
        let (o, p) = attention(&q, &k, &v, 1, 2, &[false; 3]);
        assert_eq!(o, vec![0.0, 0.0]);
        assert!(p.iter().all(|&x| x == 0.0));
    }
}
