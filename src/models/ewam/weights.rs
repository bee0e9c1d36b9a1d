//! Typed weights of the EWAM policy, resolved once from the device weights
//! by their SPEC names (section 3) and registered in a graph; a missing
//! tensor is an error naming it. The forward reads fields, never names.

use ewam_kernels::Result;

use crate::graph::{Graph, Projection, Val};
use crate::models::ewam::config::{SUBTASK_EMBED, SUBTASK_HEAD};
use crate::models::ewam::DeviceWeights;

/// `y = x W^T (+ b)`.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Val,
    pub bias: Option<Val>,
}

impl Projection for Linear {
    fn weight(&self) -> &Val {
        &self.weight
    }
    fn bias(&self) -> Option<&Val> {
        self.bias.as_ref()
    }
}

/// Looks tensors up by name under a prefix and registers them in the graph.
struct Lookup<'a> {
    w: &'a DeviceWeights,
    g: &'a mut Graph,
}

impl Lookup<'_> {
    fn get(&mut self, name: &str) -> Result<Val> {
        let t = self.w.get(name)?;
        Ok(self.g.external(t))
    }
    fn opt(&mut self, name: &str) -> Option<Val> {
        self.w.opt(name).map(|t| self.g.external(t))
    }
    /// `{p}.weight` and `{p}.bias` (both required).
    fn linear(&mut self, p: &str) -> Result<Linear> {
        Ok(Linear {
            weight: self.get(&format!("{p}.weight"))?,
            bias: Some(self.get(&format!("{p}.bias"))?),
        })
    }
    /// `{p}.weight` and `{p}.bias` if the model has one.
    fn linear_opt_bias(&mut self, p: &str) -> Result<Linear> {
        Ok(Linear {
            weight: self.get(&format!("{p}.weight"))?,
            bias: self.opt(&format!("{p}.bias")),
        })
    }
    /// The projections `{p}.{x}` for `x` in `parts` as one (weights stacked
    /// by rows, biases alike), when the upload placed them side by side and
    /// they all have biases or none do.
    fn fused(&mut self, p: &str, parts: &[&str]) -> Option<Linear> {
        let names =
            |s: &str| -> Vec<String> { parts.iter().map(|x| format!("{p}.{x}.{s}")).collect() };
        let (w, b) = (names("weight"), names("bias"));
        let (w, b): (Vec<&str>, Vec<&str>) = (
            w.iter().map(String::as_str).collect(),
            b.iter().map(String::as_str).collect(),
        );
        let weight = self.w.fused(&w)?;
        let bias = match b.iter().filter(|n| self.w.opt(n).is_some()).count() {
            0 => None,
            n if n == b.len() => Some(self.w.fused(&b)?),
            _ => return None,
        };
        Some(Linear {
            weight: self.g.external(&weight),
            bias: bias.map(|t| self.g.external(&t)),
        })
    }
}

/// A video or action block (Wan-style, adaLN with a 6-chunk modulation).
#[derive(Debug, Clone)]
pub struct BlockWeights {
    /// `[1, 6, dim]`: shift, scale, gate of attention; shift, scale, gate of the FFN.
    pub modulation: Val,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    /// Q, K and V as one projection (one GEMM), when the weights are one
    /// buffer; K and V alone likewise.
    pub qkv: Option<Linear>,
    pub kv: Option<Linear>,
    pub o: Linear,
    pub norm_q: Val,
    pub norm_k: Val,
    pub ffn_in: Linear,
    pub ffn_out: Linear,
    /// Text cross-attention (video blocks with `cross_attn`).
    pub cross: Option<CrossWeights>,
}

/// Wan's text cross-attention in a video block.
#[derive(Debug, Clone)]
pub struct CrossWeights {
    /// LayerNorm with weight and bias before the queries.
    pub norm3_weight: Val,
    pub norm3_bias: Val,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    /// K and V as one projection, when the weights are one buffer.
    pub kv: Option<Linear>,
    pub o: Linear,
    pub norm_q: Val,
    pub norm_k: Val,
}

/// A VL block (RMSNorm, no biases on the output).
#[derive(Debug, Clone)]
pub struct VlBlockWeights {
    pub norm: Val,
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    /// K and V as one projection, when the weights are one buffer.
    pub kv: Option<Linear>,
    pub o: Val,
    pub norm_q: Val,
    pub norm_k: Val,
}

/// `e = L2(SiLU(L0(sinusoid(t))))`, `e0 = P1(SiLU(e))`.
#[derive(Debug, Clone)]
pub struct TimeWeights {
    pub embedding_0: Linear,
    pub embedding_2: Linear,
    pub projection: Linear,
}

/// `Lin(LN(x)(1 + scale) + shift)` with `(shift, scale) = modulation + e`.
#[derive(Debug, Clone)]
pub struct HeadWeights {
    /// `[1, 2, dim]`
    pub modulation: Val,
    pub head: Linear,
}

#[derive(Debug, Clone)]
pub struct VideoWeights {
    /// The patch embedding as a matrix `[dim, patch_features]`.
    pub patch_embedding: Linear,
    pub time: TimeWeights,
    /// Text embedding MLP (`cross_attn` models): GELU between the two.
    pub text_embedding: Option<(Linear, Linear)>,
    pub blocks: Vec<BlockWeights>,
    pub head: HeadWeights,
}

#[derive(Debug, Clone)]
pub struct ActionWeights {
    pub state_embedding: Linear,
    pub action_embedding: Linear,
    /// `[registers, dim]`
    pub registers: Option<Val>,
    pub time: TimeWeights,
    pub blocks: Vec<BlockWeights>,
    pub head: HeadWeights,
    /// Phase head MLP (SiLU between the two), if the model has one.
    pub phase_head: Option<(Linear, Linear)>,
}

/// Every weight the GPU forward reads.
#[derive(Debug, Clone)]
pub struct EwamWeights {
    pub video: VideoWeights,
    pub action: ActionWeights,
    pub vl: Vec<VlBlockWeights>,
    /// The subtask decoder (post-trained models, SPEC section 12).
    pub subtask: Option<SubtaskWeights>,
}

/// One attention of a subtask decoder layer (no biases; per-head norms).
#[derive(Debug, Clone)]
pub struct DecoderAttention {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
    pub q_norm: Val,
    pub k_norm: Val,
}

/// A subtask decoder layer: causal self-attention, cross-attention to the
/// memory, SwiGLU.
#[derive(Debug, Clone)]
pub struct DecoderLayer {
    pub ln1: Val,
    pub ln2: Val,
    pub ln3: Val,
    pub self_attn: DecoderAttention,
    pub cross_attn: DecoderAttention,
    pub gate: Linear,
    pub up: Linear,
    pub down: Linear,
}

/// The subtask decoder (SPEC section 12).
#[derive(Debug, Clone)]
pub struct SubtaskWeights {
    pub mem_action: Linear,
    pub mem_vl: Linear,
    pub layers: Vec<DecoderLayer>,
    pub norm: Val,
    /// `[vocab, vl.dim]`: the token embedding, and the output head unless
    /// `head` is set (an untied Qwen3-VL checkpoint's `lm_head`).
    pub embed: Val,
    pub head: Option<Val>,
}

impl EwamWeights {
    /// Resolve every tensor of `w` and register it in `g`.
    pub fn register(g: &mut Graph, w: &DeviceWeights) -> Result<EwamWeights> {
        let cfg = &w.config;
        let mut l = Lookup { w, g };
        let video = VideoWeights {
            patch_embedding: Linear {
                weight: l
                    .get("video.patch_embedding.weight")?
                    .reshape(&[cfg.video.dim, cfg.patch_features()])?,
                bias: Some(l.get("video.patch_embedding.bias")?),
            },
            time: time(&mut l, "video")?,
            text_embedding: if cfg.video.cross_attn {
                Some((
                    l.linear("video.text_embedding.0")?,
                    l.linear("video.text_embedding.2")?,
                ))
            } else {
                None
            },
            blocks: (0..cfg.layers)
                .map(|i| block(&mut l, &format!("video.blocks.{i}"), cfg.video.cross_attn))
                .collect::<Result<_>>()?,
            head: head(&mut l, "video")?,
        };
        let action = ActionWeights {
            state_embedding: l.linear("action.state_embedding")?,
            action_embedding: l.linear("action.action_embedding")?,
            registers: if cfg.action.registers > 0 {
                Some(l.get("action.registers")?)
            } else {
                None
            },
            time: time(&mut l, "action")?,
            blocks: (0..cfg.layers)
                .map(|i| block(&mut l, &format!("action.blocks.{i}"), false))
                .collect::<Result<_>>()?,
            head: head(&mut l, "action")?,
            phase_head: if cfg.action.phase_head_dim > 0 {
                Some((
                    l.linear("action.phase_head.0")?,
                    l.linear("action.phase_head.2")?,
                ))
            } else {
                None
            },
        };
        let vl = (0..cfg.layers)
            .map(|i| vl_block(&mut l, &format!("vl.blocks.{i}")))
            .collect::<Result<_>>()?;
        let subtask = match &cfg.subtask {
            Some(t) => Some(subtask(&mut l, t.layers)?),
            None => None,
        };
        Ok(EwamWeights {
            video,
            action,
            vl,
            subtask,
        })
    }
}

/// `{p}.weight` alone as a projection.
fn matrix(l: &mut Lookup<'_>, p: &str) -> Result<Linear> {
    Ok(Linear {
        weight: l.get(&format!("{p}.weight"))?,
        bias: None,
    })
}

fn decoder_attention(l: &mut Lookup<'_>, p: &str) -> Result<DecoderAttention> {
    Ok(DecoderAttention {
        q: matrix(l, &format!("{p}.q"))?,
        k: matrix(l, &format!("{p}.k"))?,
        v: matrix(l, &format!("{p}.v"))?,
        o: matrix(l, &format!("{p}.o"))?,
        q_norm: l.get(&format!("{p}.q_norm.weight"))?,
        k_norm: l.get(&format!("{p}.k_norm.weight"))?,
    })
}

fn subtask(l: &mut Lookup<'_>, layers: usize) -> Result<SubtaskWeights> {
    let layer = |l: &mut Lookup<'_>, i: usize| -> Result<DecoderLayer> {
        let p = format!("subtask.layers.{i}");
        Ok(DecoderLayer {
            ln1: l.get(&format!("{p}.ln1.weight"))?,
            ln2: l.get(&format!("{p}.ln2.weight"))?,
            ln3: l.get(&format!("{p}.ln3.weight"))?,
            self_attn: decoder_attention(l, &format!("{p}.self_attn"))?,
            cross_attn: decoder_attention(l, &format!("{p}.cross_attn"))?,
            gate: matrix(l, &format!("{p}.mlp.gate"))?,
            up: matrix(l, &format!("{p}.mlp.up"))?,
            down: matrix(l, &format!("{p}.mlp.down"))?,
        })
    };
    Ok(SubtaskWeights {
        mem_action: l.linear("subtask.mem_action")?,
        mem_vl: l.linear("subtask.mem_vl")?,
        layers: (0..layers).map(|i| layer(l, i)).collect::<Result<_>>()?,
        norm: l.get("subtask.norm.weight")?,
        embed: l.opt(SUBTASK_EMBED).ok_or_else(no_embedding)?,
        head: l.opt(SUBTASK_HEAD),
    })
}

fn no_embedding() -> crate::Error {
    crate::Error::config(
        SUBTASK_EMBED,
        "the policy file has no subtask embedding: the decoder then reads the Qwen3-VL \
         checkpoint's (run with --vl DIR or --bundle DIR)",
    )
}

fn time(l: &mut Lookup<'_>, s: &str) -> Result<TimeWeights> {
    Ok(TimeWeights {
        embedding_0: l.linear(&format!("{s}.time_embedding.0"))?,
        embedding_2: l.linear(&format!("{s}.time_embedding.2"))?,
        projection: l.linear(&format!("{s}.time_projection.1"))?,
    })
}

fn head(l: &mut Lookup<'_>, s: &str) -> Result<HeadWeights> {
    Ok(HeadWeights {
        modulation: l.get(&format!("{s}.head.modulation"))?,
        head: l.linear(&format!("{s}.head.head"))?,
    })
}

fn block(l: &mut Lookup<'_>, p: &str, cross: bool) -> Result<BlockWeights> {
    let a = format!("{p}.self_attn");
    Ok(BlockWeights {
        modulation: l.get(&format!("{p}.modulation"))?,
        q: l.linear_opt_bias(&format!("{a}.q"))?,
        k: l.linear_opt_bias(&format!("{a}.k"))?,
        v: l.linear_opt_bias(&format!("{a}.v"))?,
        qkv: l.fused(&a, &["q", "k", "v"]),
        kv: l.fused(&a, &["k", "v"]),
        o: l.linear(&format!("{a}.o"))?,
        norm_q: l.get(&format!("{a}.norm_q.weight"))?,
        norm_k: l.get(&format!("{a}.norm_k.weight"))?,
        ffn_in: l.linear(&format!("{p}.ffn.0"))?,
        ffn_out: l.linear(&format!("{p}.ffn.2"))?,
        cross: if cross {
            let c = format!("{p}.cross_attn");
            Some(CrossWeights {
                norm3_weight: l.get(&format!("{p}.norm3.weight"))?,
                norm3_bias: l.get(&format!("{p}.norm3.bias"))?,
                q: l.linear(&format!("{c}.q"))?,
                k: l.linear_opt_bias(&format!("{c}.k"))?,
                v: l.linear_opt_bias(&format!("{c}.v"))?,
                kv: l.fused(&c, &["k", "v"]),
                o: l.linear(&format!("{c}.o"))?,
                norm_q: l.get(&format!("{c}.norm_q.weight"))?,
                norm_k: l.get(&format!("{c}.norm_k.weight"))?,
            })
        } else {
            None
        },
    })
}

fn vl_block(l: &mut Lookup<'_>, p: &str) -> Result<VlBlockWeights> {
    let a = format!("{p}.self_attn");
    Ok(VlBlockWeights {
        norm: l.get(&format!("{p}.norm.weight"))?,
        q: l.linear_opt_bias(&format!("{a}.q"))?,
        k: l.linear_opt_bias(&format!("{a}.k"))?,
        v: l.linear_opt_bias(&format!("{a}.v"))?,
        kv: l.fused(&a, &["k", "v"]),
        o: l.get(&format!("{a}.o.weight"))?,
        norm_q: l.get(&format!("{a}.norm_q.weight"))?,
        norm_k: l.get(&format!("{a}.norm_k.weight"))?,
    })
}
