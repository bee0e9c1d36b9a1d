//! The subtask decoder of post-trained checkpoints (SPEC section 12) on the
//! CPU: the plain reference the GPU decoder ([`super::subtask_forward`]) is
//! tested against.
//!
//! ```text
//! Mem     = [mem_action(h_A) ; mem_vl(h_L)]          [1 + chunk + registers + n_valid, D]
//! x       = E[token]                                 (token j-1's argmax; start_token first)
//! layer i: x += o(attn(rope_j(RMS_h(q)), rope(RMS_h(k)) cache, v cache))   causal self-attention
//!          x += o(attn(RMS_h(q), RMS_h(k(Mem)), v(Mem)))                   cross-attention
//!          x += down(SiLU(gate(h)) * up(h)),  h = RMS(x, ln3)
//! logits  = RMS(x, norm) E^T;  next = argmax (ties: the lowest id)
//! ```
//!
//! Generation stops before any of `end_tokens` or after `max_tokens` tokens;
//! `tokens` holds the generated ids, `-1` after the end.

use ewam_kernels::argmax::argmax_cpu;
use ewam_kernels::gemm::silu_cpu;
use ewam_kernels::head_rope::rope_half_table;

use super::config::SubtaskConfig;
use super::reference::linear;
use super::Weights;
use crate::math::{dot, rmsnorm};
use crate::models::qwen3vl::positions::rotate_half;
use crate::{Error, Result};

pub use super::config::SUBTASK_EMBED as EMBED;

/// One sample's decoded subtask.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    /// `[max_tokens]`: generated ids, `-1` after the end.
    pub tokens: Vec<i32>,
    /// Generated ids before the end.
    pub length: usize,
    /// The memory `[rows, D]`.
    pub memory: Vec<f32>,
    /// The logits of the first generated position `[vocab]`.
    pub first_logits: Vec<f32>,
}

/// FLOPs of one generated token of one sample at decoder config `c`, width
/// `dim` and vocabulary `vocab` (the projections, the SwiGLU and the head
/// `E^T`; attention over the cache and the memory is left out): 0.857
/// GFLOP at SPEC 12's sizes with Qwen3-VL's head (`docs/PERFORMANCE.md`).
pub fn flops_per_token(c: &SubtaskConfig, dim: usize, vocab: usize) -> f64 {
    let (qw, kw) = (c.heads * c.head_dim, c.kv_heads * c.head_dim);
    let self_attn = 2 * dim * qw + 2 * dim * kw;
    let cross = 2 * dim * qw;
    let mlp = 3 * dim * c.ffn_dim;
    2.0 * (c.layers * (self_attn + cross + mlp) + vocab * dim) as f64
}

/// The decoder's weights by name (the CPU reference reads the host copy).
struct Dec<'a> {
    w: &'a Weights,
    c: &'a SubtaskConfig,
    dim: usize,
    embed: &'a [f32],
    vocab: usize,
}

/// One layer's cached keys and values (`[rows, kv_heads * head_dim]`).
#[derive(Default)]
struct Kv {
    k: Vec<f32>,
    v: Vec<f32>,
}

impl Dec<'_> {
    fn t(&self, name: &str) -> Result<&[f32]> {
        self.w.get(name)
    }

    /// `{p}.weight` (no bias) of `out` rows over `x`.
    fn lin(&self, p: &str, x: &[f32], out: usize) -> Result<Vec<f32>> {
        Ok(linear(x, self.t(&format!("{p}.weight"))?, None, out))
    }

    /// `RMS(x, {p}.weight)` row by row.
    fn rms(&self, p: &str, x: &[f32]) -> Result<Vec<f32>> {
        Ok(rmsnorm(x, self.t(&format!("{p}.weight"))?, self.c.eps))
    }

    /// K (per-head normed) and V of `x` rows through attention `a`.
    fn kv(&self, a: &str, x: &[f32]) -> Result<Kv> {
        let kw = self.c.kv_heads * self.c.head_dim;
        let k = self.rms(&format!("{a}.k_norm"), &self.lin(&format!("{a}.k"), x, kw)?)?;
        let v = self.lin(&format!("{a}.v"), x, kw)?;
        Ok(Kv { k, v })
    }

    /// One query row over every row of `kv`, grouped heads.
    fn attend(&self, q: &[f32], kv: &Kv) -> Vec<f32> {
        let (heads, kvh, hd) = (self.c.heads, self.c.kv_heads, self.c.head_dim);
        let kw = kvh * hd;
        let n = kv.k.len() / kw;
        let scale = 1.0 / (hd as f64).sqrt();
        let mut out = vec![0f32; heads * hd];
        for h in 0..heads {
            let g = h / (heads / kvh);
            let qh = &q[h * hd..(h + 1) * hd];
            let s: Vec<f64> = (0..n)
                .map(|j| dot(qh, &kv.k[j * kw + g * hd..][..hd]) * scale)
                .collect();
            let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let p: Vec<f64> = s.iter().map(|&x| (x - max).exp()).collect();
            let sum: f64 = p.iter().sum();
            for d in 0..hd {
                let o: f64 = (0..n)
                    .map(|j| p[j] * kv.v[j * kw + g * hd + d] as f64)
                    .sum();
                out[h * hd + d] = (o / sum) as f32;
            }
        }
        out
    }

    /// `x += o(attn)` of one row.
    fn residual(&self, x: &mut [f32], p: &str, attn: &[f32]) -> Result<()> {
        let y = self.lin(p, attn, self.dim)?;
        for (a, b) in x.iter_mut().zip(y) {
            *a = (*a as f64 + b as f64) as f32;
        }
        Ok(())
    }

    /// Layer `i` on the token at position `pos` (row `x`), appending its K/V
    /// to `cache` and reading the memory's `mem`.
    fn layer(&self, i: usize, x: &mut [f32], pos: usize, cache: &mut Kv, mem: &Kv) -> Result<()> {
        let c = self.c;
        let (hd, qw) = (c.head_dim, c.heads * c.head_dim);
        let p = format!("subtask.layers.{i}");
        let rope = rope_half_table(&[pos as u32], hd, c.rope_theta);

        let h = self.rms(&format!("{p}.ln1"), x)?;
        let a = format!("{p}.self_attn");
        let mut q = self.rms(
            &format!("{a}.q_norm"),
            &self.lin(&format!("{a}.q"), &h, qw)?,
        )?;
        let Kv { mut k, v } = self.kv(&a, &h)?;
        q.chunks_exact_mut(hd).for_each(|r| rotate_half(r, &rope));
        k.chunks_exact_mut(hd).for_each(|r| rotate_half(r, &rope));
        cache.k.extend(k);
        cache.v.extend(v);
        let o = self.attend(&q, cache);
        self.residual(x, &format!("{a}.o"), &o)?;

        let h = self.rms(&format!("{p}.ln2"), x)?;
        let a = format!("{p}.cross_attn");
        let q = self.rms(
            &format!("{a}.q_norm"),
            &self.lin(&format!("{a}.q"), &h, qw)?,
        )?;
        let o = self.attend(&q, mem);
        self.residual(x, &format!("{a}.o"), &o)?;

        let h = self.rms(&format!("{p}.ln3"), x)?;
        let gate = self.lin(&format!("{p}.mlp.gate"), &h, c.ffn_dim)?;
        let up = self.lin(&format!("{p}.mlp.up"), &h, c.ffn_dim)?;
        let act: Vec<f32> = gate
            .iter()
            .zip(&up)
            .map(|(&g, &u)| (silu_cpu(g) as f64 * u as f64) as f32)
            .collect();
        self.residual(x, &format!("{p}.mlp.down"), &act)
    }

    /// `RMS(x, norm) E^T`.
    fn logits(&self, x: &[f32]) -> Result<Vec<f32>> {
        let h = self.rms("subtask.norm", x)?;
        Ok(linear(&h, self.embed, None, self.vocab))
    }
}

/// Greedy decoding of one sample from its action-stream rows `h_a`
/// `[1 + chunk + registers, action.dim]` and valid VL rows `h_l`
/// `[n_valid, vl.dim]` after the last block of the last step.
pub fn decode(w: &Weights, h_a: &[f32], h_l: &[f32]) -> Result<Decoded> {
    let cfg = &w.config;
    let Some(c) = &cfg.subtask else {
        return Err(Error::config("subtask", "the model has no subtask decoder"));
    };
    let dim = cfg.vl.dim;
    let embed = w.get(EMBED)?;
    let vocab = embed.len() / dim;
    c.check_vocab(vocab, EMBED)?;
    let d = Dec {
        w,
        c,
        dim,
        embed,
        vocab,
    };
    let memory = [
        linear(
            h_a,
            w.get("subtask.mem_action.weight")?,
            Some(w.get("subtask.mem_action.bias")?),
            dim,
        ),
        linear(
            h_l,
            w.get("subtask.mem_vl.weight")?,
            Some(w.get("subtask.mem_vl.bias")?),
            dim,
        ),
    ]
    .concat();
    let mem: Vec<Kv> = (0..c.layers)
        .map(|i| d.kv(&format!("subtask.layers.{i}.cross_attn"), &memory))
        .collect::<Result<_>>()?;
    let mut cache: Vec<Kv> = (0..c.layers).map(|_| Kv::default()).collect();

    let mut tokens = vec![-1i32; c.max_tokens];
    let (mut length, mut first_logits) = (0, Vec::new());
    let mut token = c.start_token as usize;
    for (pos, slot) in tokens.iter_mut().enumerate() {
        let mut x = embed[token * dim..(token + 1) * dim].to_vec();
        for (i, (kv, m)) in cache.iter_mut().zip(&mem).enumerate() {
            d.layer(i, &mut x, pos, kv, m)?;
        }
        let logits = d.logits(&x)?;
        token = argmax_cpu(&logits, d.vocab, 1, d.vocab)[0] as usize;
        if pos == 0 {
            first_logits = logits;
        }
        if c.end_tokens.contains(&(token as u32)) {
            break;
        }
        *slot = token as i32;
        length += 1;
    }
    Ok(Decoded {
        tokens,
        length,
        memory,
        first_logits,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flops_per_token_at_the_paper_sizes() {
        let f = flops_per_token(&SubtaskConfig::paper(), 2048, 151_936);
        assert_eq!(f, 2.0 * 428_605_440.0);
    }

    #[test]
    fn rope_table_rotates_by_position_times_frequency() {
        // The decoder's RoPE row at a position (SPEC 12: w_k = theta^(-2k/d)).
        let r = rope_half_table(&[3], 8, 100.0);
        assert_eq!(r.len(), 8);
        assert!((r[0] - 3f32.cos()).abs() < 1e-7 && (r[1] - 3f32.sin()).abs() < 1e-7);
        let a = 3.0 * 100f64.powf(-2.0 * 3.0 / 8.0);
        assert!((r[6] as f64 - a.cos()).abs() < 1e-7);
        assert_eq!(rope_half_table(&[0], 4, 1e6), vec![1.0, 0.0, 1.0, 0.0]);
    }
}
