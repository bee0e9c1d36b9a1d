//! The complete list of tensors (name, shape) a weights file holds for a
//! config (SPEC section 5), checked by the loader and written by
//! `ewam init-weights`.
//!
//! With `hd = heads * head_dim`, `P = C*pt*ph*pw`, per block `l`:
//!
//! ```text
//! video.patch_embedding.weight [dim, C, pt, ph, pw]   .bias [dim]
//! video.time_embedding.0 [dim, freq_dim]  .2 [dim, dim]   (weight + bias)
//! video.time_projection.1 [6*dim, dim]                    (weight + bias)
//! video.blocks.l.self_attn.{q,k,v} [hd, dim]  .o [dim, hd] (weight + bias)
//! video.blocks.l.self_attn.{norm_q,norm_k}.weight [hd]
//! video.blocks.l.ffn.0 [ffn_dim, dim]  .2 [dim, ffn_dim]   (weight + bias)
//! video.blocks.l.modulation [1, 6, dim]
//! video.head.head [P, dim] (weight + bias)   video.head.modulation [1, 2, dim]
//! cross_attn only:
//!   video.text_embedding.0 [dim, text_dim]  .2 [dim, dim]  (weight + bias)
//!   video.blocks.l.cross_attn.* as self_attn: {q,k,v} [hd, dim], o [dim, hd] (weight + bias),
//!     {norm_q,norm_k}.weight [hd]
//!   video.blocks.l.norm3.{weight,bias} [dim]
//! action.action_embedding [dim, action_dim]  action.state_embedding [dim, state_dim]
//! action.registers [registers, dim]; time_embedding/time_projection/blocks/head as video
//!   (head.head [action_dim, dim]), no cross_attn
//! action.phase_head.0 [phase_head_dim, dim]  .2 [1, phase_head_dim]  (phase_head_dim > 0)
//! vl.blocks.l.norm.weight [vl.dim]  vl.blocks.l.self_attn.{q,k,v}.weight [hd, vl.dim]
//! vl.blocks.l.self_attn.o.weight [vl.dim, hd]  vl.blocks.l.self_attn.{norm_q,norm_k}.weight [hd]
//! subtask decoder (SPEC 12; qw = heads*head_dim, kw = kv_heads*head_dim, D = vl.dim):
//!   subtask.mem_action [D, action.dim]  subtask.mem_vl [D, D]  (weight + bias)
//!   subtask.layers.i.{ln1,ln2,ln3}.weight [D]
//!   subtask.layers.i.{self_attn,cross_attn}.{q [qw, D], k, v [kw, D], o [D, qw]}.weight
//!   subtask.layers.i.{self_attn,cross_attn}.{q_norm,k_norm}.weight [head_dim]
//!   subtask.layers.i.mlp.{gate,up} [ffn_dim, D]  .down [D, ffn_dim]  subtask.norm.weight [D]
//!   optional: subtask.embed_tokens.weight [vocab, D] (see `checkpoint::expected`)
//! ```
//!
//! Two facts come from the fixtures rather than the SPEC text: the text
//! embedding has biases and exists only with `cross_attn`; the VL stream has
//! no biases at all. (Wan has dim = hd, where every cross-attention shape is
//! `[dim, dim]`.)

use super::config::Config;

/// How `init-weights` fills a tensor (see `weights::init_value`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// A `[out, in...]` matrix: U(-sqrt(3/fan_in), sqrt(3/fan_in)), variance 1/fan_in.
    Matrix { fan_in: usize },
    /// A norm scale: 1 + 0.1 U(-1, 1).
    Norm,
    /// A bias: 0.02 U(-1, 1).
    Bias,
    /// A modulation table: 0.1 U(-1, 1).
    Modulation,
    /// Learned registers: U(-1, 1).
    Registers,
}

/// One expected tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

struct Builder(Vec<TensorSpec>);

impl Builder {
    fn push(&mut self, name: String, shape: Vec<usize>, init: Init) {
        self.0.push(TensorSpec { name, shape, init });
    }
    /// `{p}.weight [out, inp]` and `{p}.bias [out]`.
    fn linear(&mut self, p: &str, out: usize, inp: usize) {
        self.push(
            format!("{p}.weight"),
            vec![out, inp],
            Init::Matrix { fan_in: inp },
        );
        self.push(format!("{p}.bias"), vec![out], Init::Bias);
    }
    /// `{p}.weight [out, inp]` only.
    fn matrix(&mut self, p: &str, out: usize, inp: usize) {
        self.push(
            format!("{p}.weight"),
            vec![out, inp],
            Init::Matrix { fan_in: inp },
        );
    }
    fn norm(&mut self, p: &str, n: usize) {
        self.push(format!("{p}.weight"), vec![n], Init::Norm);
    }
    /// The time embedding MLP and the 6-way projection of a stream.
    fn time(&mut self, s: &str, dim: usize, freq_dim: usize) {
        self.linear(&format!("{s}.time_embedding.0"), dim, freq_dim);
        self.linear(&format!("{s}.time_embedding.2"), dim, dim);
        self.linear(&format!("{s}.time_projection.1"), 6 * dim, dim);
    }
    /// Self-attention, FFN and modulation of one video/action block.
    fn block(&mut self, p: &str, dim: usize, ffn: usize, hd: usize) {
        for x in ["q", "k", "v"] {
            self.linear(&format!("{p}.self_attn.{x}"), hd, dim);
        }
        self.linear(&format!("{p}.self_attn.o"), dim, hd);
        self.norm(&format!("{p}.self_attn.norm_q"), hd);
        self.norm(&format!("{p}.self_attn.norm_k"), hd);
        self.linear(&format!("{p}.ffn.0"), ffn, dim);
        self.linear(&format!("{p}.ffn.2"), dim, ffn);
        self.push(format!("{p}.modulation"), vec![1, 6, dim], Init::Modulation);
    }
    fn head(&mut self, s: &str, out: usize, dim: usize) {
        self.linear(&format!("{s}.head.head"), out, dim);
        self.push(
            format!("{s}.head.modulation"),
            vec![1, 2, dim],
            Init::Modulation,
        );
    }
}

/// Every tensor of a model with config `cfg`, in a fixed logical order
/// (stream by stream, embeddings, blocks, heads). Assumes `cfg` validated.
pub fn schema(cfg: &Config) -> Vec<TensorSpec> {
    let hd = cfg.hd();
    let v = &cfg.video;
    let a = &cfg.action;
    let mut b = Builder(Vec::new());

    // ---- video ----
    let [pt, ph, pw] = v.patch;
    let c = v.latent_channels;
    b.push(
        "video.patch_embedding.weight".into(),
        vec![v.dim, c, pt, ph, pw],
        Init::Matrix {
            fan_in: cfg.patch_features(),
        },
    );
    b.push("video.patch_embedding.bias".into(), vec![v.dim], Init::Bias);
    b.time("video", v.dim, v.freq_dim);
    if v.cross_attn {
        b.linear("video.text_embedding.0", v.dim, v.text_dim);
        b.linear("video.text_embedding.2", v.dim, v.dim);
    }
    for l in 0..cfg.layers {
        let p = format!("video.blocks.{l}");
        b.block(&p, v.dim, v.ffn_dim, hd);
        if v.cross_attn {
            // Same shapes as self_attn (SPEC 5); k/v read the dim-wide context.
            for x in ["q", "k", "v"] {
                b.linear(&format!("{p}.cross_attn.{x}"), hd, v.dim);
            }
            b.linear(&format!("{p}.cross_attn.o"), v.dim, hd);
            b.norm(&format!("{p}.cross_attn.norm_q"), hd);
            b.norm(&format!("{p}.cross_attn.norm_k"), hd);
            b.norm(&format!("{p}.norm3"), v.dim);
            b.push(format!("{p}.norm3.bias"), vec![v.dim], Init::Bias);
        }
    }
    b.head("video", cfg.patch_features(), v.dim);

    // ---- action ----
    b.linear("action.action_embedding", a.dim, a.action_dim);
    b.linear("action.state_embedding", a.dim, a.state_dim);
    b.push(
        "action.registers".into(),
        vec![a.registers, a.dim],
        Init::Registers,
    );
    b.time("action", a.dim, a.freq_dim);
    for l in 0..cfg.layers {
        b.block(&format!("action.blocks.{l}"), a.dim, a.ffn_dim, hd);
    }
    b.head("action", a.action_dim, a.dim);
    if a.phase_head_dim > 0 {
        b.linear("action.phase_head.0", a.phase_head_dim, a.dim);
        b.linear("action.phase_head.2", 1, a.phase_head_dim);
    }

    // ---- VL (no biases) ----
    let d = cfg.vl.dim;
    for l in 0..cfg.layers {
        let p = format!("vl.blocks.{l}");
        b.norm(&format!("{p}.norm"), d);
        for x in ["q", "k", "v"] {
            b.matrix(&format!("{p}.self_attn.{x}"), hd, d);
        }
        b.matrix(&format!("{p}.self_attn.o"), d, hd);
        b.norm(&format!("{p}.self_attn.norm_q"), hd);
        b.norm(&format!("{p}.self_attn.norm_k"), hd);
    }

    // ---- subtask decoder (no biases but the memory's) ----
    if let Some(t) = &cfg.subtask {
        let (qw, kw) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
        b.linear("subtask.mem_action", d, a.dim);
        b.linear("subtask.mem_vl", d, d);
        for i in 0..t.layers {
            let p = format!("subtask.layers.{i}");
            for ln in ["ln1", "ln2", "ln3"] {
                b.norm(&format!("{p}.{ln}"), d);
            }
            for at in ["self_attn", "cross_attn"] {
                b.matrix(&format!("{p}.{at}.q"), qw, d);
                b.matrix(&format!("{p}.{at}.k"), kw, d);
                b.matrix(&format!("{p}.{at}.v"), kw, d);
                b.matrix(&format!("{p}.{at}.o"), d, qw);
                b.norm(&format!("{p}.{at}.q_norm"), t.head_dim);
                b.norm(&format!("{p}.{at}.k_norm"), t.head_dim);
            }
            b.matrix(&format!("{p}.mlp.gate"), t.ffn_dim, d);
            b.matrix(&format!("{p}.mlp.up"), t.ffn_dim, d);
            b.matrix(&format!("{p}.mlp.down"), d, t.ffn_dim);
        }
        b.norm("subtask.norm", d);
    }
    b.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_counts_match_the_fixtures() {
        let mut c = Config::tiny();
        assert_eq!(schema(&c).len(), 140);
        c.video.cross_attn = true;
        assert_eq!(schema(&c).len(), 180);
        c.action.phase_head_dim = 0;
        assert_eq!(schema(&c).len(), 176);
    }

    #[test]
    fn names_are_unique() {
        let mut c = Config::tiny();
        c.video.cross_attn = true;
        let s = schema(&c);
        let mut names: Vec<&str> = s.iter().map(|t| t.name.as_str()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), s.len());
    }
}
