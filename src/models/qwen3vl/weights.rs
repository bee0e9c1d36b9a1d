//! Qwen3-VL weights: the typed tensors of a checkpoint, generic over their
//! storage, and the loader of a Hugging Face checkpoint directory.
//!
//! [`build`] is the one place that knows every tensor: it asks `get` for each
//! by its checkpoint name and expected shape, so the GPU side builds
//! `Qwen3VlWeights<Val>` (graph buffers), the CPU reference
//! `Qwen3VlWeights<HostTensor>` ([`load_host`]), and [`schema`] the list of
//! `(name, shape)` with `T = ()`. Names (`Qwen3VLModel` under
//! `Qwen3VLForConditionalGeneration`):
//!
//! ```text
//! model.visual.patch_embed.proj.{weight [hidden, C, T, P, P], bias [hidden]}
//! model.visual.pos_embed.weight                         [S*S, hidden]
//! model.visual.blocks.{i}.norm1|norm2.{weight, bias}    [hidden]
//! model.visual.blocks.{i}.attn.qkv.{weight, bias}       [3 hidden, hidden], [3 hidden]
//! model.visual.blocks.{i}.attn.proj.{weight, bias}      [hidden, hidden], [hidden]
//! model.visual.blocks.{i}.mlp.linear_fc1.{weight, bias} [inter, hidden], [inter]
//! model.visual.blocks.{i}.mlp.linear_fc2.{weight, bias} [hidden, inter], [hidden]
//! model.visual.merger.norm.{weight, bias}               [hidden]
//! model.visual.deepstack_merger_list.{j}.norm.{weight, bias}   [m*m hidden]
//! model.visual.(merger|deepstack_merger_list.{j}).linear_fc1   [m*m hidden, m*m hidden] + bias
//! model.visual.(merger|deepstack_merger_list.{j}).linear_fc2   [out_hidden, m*m hidden] + bias
//! model.language_model.embed_tokens.weight              [vocab, D]
//! model.language_model.layers.{l}.input_layernorm.weight, post_attention_layernorm.weight [D]
//! model.language_model.layers.{l}.self_attn.q_proj.weight [heads hd, D]  (+ bias if attention_bias)
//! model.language_model.layers.{l}.self_attn.k_proj|v_proj.weight [kv hd, D] (+ bias)
//! model.language_model.layers.{l}.self_attn.o_proj.weight [D, heads hd] (+ bias)
//! model.language_model.layers.{l}.self_attn.q_norm|k_norm.weight [hd]
//! model.language_model.layers.{l}.mlp.gate_proj|up_proj.weight [I, D], down_proj.weight [D, I]
//! model.language_model.norm.weight                      [D]
//! ```
//!
//! The patch embedding is a Conv3d with kernel = stride = `[T, P, P]`; its
//! weight is kept as stored, `[hidden, C, T, P, P]`, which row-major is the
//! GEMM weight `[hidden, C*T*P*P]` ([`VisionConfig::patch_dim`]) that
//! multiplies the `pixel_values` rows (`(c, t, p, q)` order); `get` sees the
//! 5-D shape and the GPU side views it as the 2-D matrix.
//!
//! `lm_head.weight` is part of the schema of untied checkpoints (greedy
//! generation reads it, SPEC section 12) and accepted and never read in tied
//! ones. Every other tensor of the
//! checkpoint must be one of the schema's: a missing, extra, misshapen or
//! non-float (F32/F16/BF16) tensor is an error naming it (all of them in one
//! error, like the EWAM weights file).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::config::{Qwen3VlConfig, VisionConfig};
use crate::files::checkpoint as files;
use crate::files::stfile::Header;
use crate::Result;

/// What the multi-problem error says the tensors do not match.
const SCHEMA: &str = "the Qwen3-VL config's schema";

/// Checkpoint tensors that are allowed and ignored (the tied/untied LM head).
pub const IGNORED: &[&str] = &["lm_head.weight"];

/// A linear layer `y = x W^T + b`, `W [out, in]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Linear<T> {
    pub weight: T,
    pub bias: Option<T>,
}

/// An affine LayerNorm (eps 1e-6 throughout the vision tower).
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm<T> {
    pub weight: T,
    pub bias: T,
}

/// One vision block: `x += proj(attn(norm1(x)))`, `x += fc2(gelu(fc1(norm2(x))))`.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionBlock<T> {
    pub norm1: LayerNorm<T>,
    pub qkv: Linear<T>,
    pub proj: Linear<T>,
    pub norm2: LayerNorm<T>,
    pub fc1: Linear<T>,
    pub fc2: Linear<T>,
}

/// A patch merger: LayerNorm (over `hidden` per patch for the final merger,
/// over the concatenated `m*m*hidden` for DeepStack ones), `fc1`, erf GELU, `fc2`.
#[derive(Debug, Clone, PartialEq)]
pub struct Merger<T> {
    pub norm: LayerNorm<T>,
    pub fc1: Linear<T>,
    pub fc2: Linear<T>,
}

/// The vision tower.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionWeights<T> {
    /// Conv3d as a GEMM: weight stored `[hidden, C, T, P, P]` (module docs).
    pub patch_embed: Linear<T>,
    /// `[S*S, hidden]`.
    pub pos_embed: T,
    pub blocks: Vec<VisionBlock<T>>,
    pub merger: Merger<T>,
    /// One per `deepstack_visual_indexes` entry, in that order.
    pub deepstack: Vec<Merger<T>>,
}

/// One decoder layer.
#[derive(Debug, Clone, PartialEq)]
pub struct TextLayer<T> {
    pub input_layernorm: T,
    pub q_proj: Linear<T>,
    pub k_proj: Linear<T>,
    pub v_proj: Linear<T>,
    pub o_proj: Linear<T>,
    /// `[head_dim]`, applied per head before RoPE.
    pub q_norm: T,
    pub k_norm: T,
    pub post_attention_layernorm: T,
    /// The SwiGLU MLP `down(silu(gate(x)) * up(x))`, no biases (`bias: None`).
    pub gate_proj: Linear<T>,
    pub up_proj: Linear<T>,
    pub down_proj: Linear<T>,
}

/// The language model.
#[derive(Debug, Clone, PartialEq)]
pub struct TextWeights<T> {
    /// `[vocab, D]`.
    pub embed_tokens: T,
    pub layers: Vec<TextLayer<T>>,
    /// Final RMSNorm `[D]`.
    pub norm: T,
    /// `lm_head.weight [vocab, D]` of untied checkpoints (greedy generation,
    /// SPEC section 12); tied ones read `embed_tokens`.
    pub lm_head: Option<T>,
}

impl<T> TextWeights<T> {
    /// The output head: `lm_head`, or `embed_tokens` when tied.
    pub fn head(&self) -> &T {
        self.lm_head.as_ref().unwrap_or(&self.embed_tokens)
    }
}

/// Every tensor the engine reads of a Qwen3-VL checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Qwen3VlWeights<T> {
    pub vision: VisionWeights<T>,
    pub text: TextWeights<T>,
}

type Get<'a, T> = dyn FnMut(&str, &[usize]) -> Result<T> + 'a;

fn linear<T>(
    get: &mut Get<T>,
    name: &str,
    out: usize,
    inp: usize,
    bias: bool,
) -> Result<Linear<T>> {
    Ok(Linear {
        weight: get(&format!("{name}.weight"), &[out, inp])?,
        bias: if bias {
            Some(get(&format!("{name}.bias"), &[out])?)
        } else {
            None
        },
    })
}

fn layer_norm<T>(get: &mut Get<T>, name: &str, dim: usize) -> Result<LayerNorm<T>> {
    Ok(LayerNorm {
        weight: get(&format!("{name}.weight"), &[dim])?,
        bias: get(&format!("{name}.bias"), &[dim])?,
    })
}

fn merger<T>(
    get: &mut Get<T>,
    cfg: &VisionConfig,
    name: &str,
    postshuffle: bool,
) -> Result<Merger<T>> {
    let md = cfg.merged_dim();
    let norm_dim = if postshuffle { md } else { cfg.hidden_size };
    Ok(Merger {
        norm: layer_norm(get, &format!("{name}.norm"), norm_dim)?,
        fc1: linear(get, &format!("{name}.linear_fc1"), md, md, true)?,
        fc2: linear(
            get,
            &format!("{name}.linear_fc2"),
            cfg.out_hidden_size,
            md,
            true,
        )?,
    })
}

fn vision_block<T>(get: &mut Get<T>, cfg: &VisionConfig, i: usize) -> Result<VisionBlock<T>> {
    let (h, p) = (cfg.hidden_size, format!("model.visual.blocks.{i}"));
    Ok(VisionBlock {
        norm1: layer_norm(get, &format!("{p}.norm1"), h)?,
        qkv: linear(get, &format!("{p}.attn.qkv"), 3 * h, h, true)?,
        proj: linear(get, &format!("{p}.attn.proj"), h, h, true)?,
        norm2: layer_norm(get, &format!("{p}.norm2"), h)?,
        fc1: linear(
            get,
            &format!("{p}.mlp.linear_fc1"),
            cfg.intermediate_size,
            h,
            true,
        )?,
        fc2: linear(
            get,
            &format!("{p}.mlp.linear_fc2"),
            h,
            cfg.intermediate_size,
            true,
        )?,
    })
}

fn vision<T>(get: &mut Get<T>, cfg: &VisionConfig) -> Result<VisionWeights<T>> {
    let h = cfg.hidden_size;
    let (c, t, p) = (cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size);
    let patch_embed = Linear {
        weight: get("model.visual.patch_embed.proj.weight", &[h, c, t, p, p])?,
        bias: Some(get("model.visual.patch_embed.proj.bias", &[h])?),
    };
    let pos_embed = get(
        "model.visual.pos_embed.weight",
        &[cfg.num_position_embeddings, h],
    )?;
    let blocks = (0..cfg.depth)
        .map(|i| vision_block(get, cfg, i))
        .collect::<Result<_>>()?;
    let merger_w = merger(get, cfg, "model.visual.merger", false)?;
    let deepstack = (0..cfg.deepstack_visual_indexes.len())
        .map(|j| {
            merger(
                get,
                cfg,
                &format!("model.visual.deepstack_merger_list.{j}"),
                true,
            )
        })
        .collect::<Result<_>>()?;
    Ok(VisionWeights {
        patch_embed,
        pos_embed,
        blocks,
        merger: merger_w,
        deepstack,
    })
}

fn text_layer<T>(get: &mut Get<T>, cfg: &Qwen3VlConfig, l: usize) -> Result<TextLayer<T>> {
    let t = &cfg.text;
    let (d, b, p) = (
        t.hidden_size,
        t.attention_bias,
        format!("model.language_model.layers.{l}"),
    );
    let a = format!("{p}.self_attn");
    Ok(TextLayer {
        input_layernorm: get(&format!("{p}.input_layernorm.weight"), &[d])?,
        q_proj: linear(get, &format!("{a}.q_proj"), t.q_dim(), d, b)?,
        k_proj: linear(get, &format!("{a}.k_proj"), t.kv_dim(), d, b)?,
        v_proj: linear(get, &format!("{a}.v_proj"), t.kv_dim(), d, b)?,
        o_proj: linear(get, &format!("{a}.o_proj"), d, t.q_dim(), b)?,
        q_norm: get(&format!("{a}.q_norm.weight"), &[t.head_dim])?,
        k_norm: get(&format!("{a}.k_norm.weight"), &[t.head_dim])?,
        post_attention_layernorm: get(&format!("{p}.post_attention_layernorm.weight"), &[d])?,
        gate_proj: linear(
            get,
            &format!("{p}.mlp.gate_proj"),
            t.intermediate_size,
            d,
            false,
        )?,
        up_proj: linear(
            get,
            &format!("{p}.mlp.up_proj"),
            t.intermediate_size,
            d,
            false,
        )?,
        down_proj: linear(
            get,
            &format!("{p}.mlp.down_proj"),
            d,
            t.intermediate_size,
            false,
        )?,
    })
}

/// Build the typed weights, asking `get(name, shape)` for every tensor in a
/// fixed order (vision, then text, each in module order).
pub fn build<T>(
    cfg: &Qwen3VlConfig,
    get: &mut impl FnMut(&str, &[usize]) -> Result<T>,
) -> Result<Qwen3VlWeights<T>> {
    let get: &mut Get<T> = get;
    let vision = vision(get, &cfg.vision)?;
    let d = cfg.text.hidden_size;
    let embed_tokens = get(
        "model.language_model.embed_tokens.weight",
        &[cfg.text.vocab_size, d],
    )?;
    let layers = (0..cfg.text.num_hidden_layers)
        .map(|l| text_layer(get, cfg, l))
        .collect::<Result<_>>()?;
    let norm = get("model.language_model.norm.weight", &[d])?;
    let lm_head = if cfg.tie_word_embeddings {
        None
    } else {
        Some(get("lm_head.weight", &[cfg.text.vocab_size, d])?)
    };
    Ok(Qwen3VlWeights {
        vision,
        text: TextWeights {
            embed_tokens,
            layers,
            norm,
            lm_head,
        },
    })
}

/// Every tensor `(name, shape)` a config implies, in [`build`] order.
pub fn schema(cfg: &Qwen3VlConfig) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    let mut get = |name: &str, shape: &[usize]| {
        out.push((name.to_string(), shape.to_vec()));
        Ok(())
    };
    // A recording `get` never fails.
    let _ = build(cfg, &mut get);
    out
}

pub use crate::files::checkpoint::{HostTensor, TensorInfo};

/// The single file of an unsharded checkpoint.
pub const SINGLE_FILE: &str = "model.safetensors";
/// The shard index of a sharded one.
pub const INDEX_FILE: &str = "model.safetensors.index.json";

/// An open, checked Hugging Face Qwen3-VL checkpoint directory
/// (`config.json` + `model.safetensors`, or shards listed by
/// `model.safetensors.index.json`), read by the shared
/// [`crate::files::checkpoint`] reader: only headers are read on open;
/// tensors are read one at a time.
#[derive(Debug)]
pub struct Checkpoint {
    dir: PathBuf,
    config: Qwen3VlConfig,
    ckpt: files::Checkpoint,
}

impl Checkpoint {
    /// Open `dir`: read and validate `config.json`, read the safetensors
    /// header(s) and check every tensor against the config's [`schema`].
    pub fn open(dir: impl AsRef<Path>) -> Result<Checkpoint> {
        let dir = dir.as_ref();
        let config = Qwen3VlConfig::load(&dir.join("config.json"))?;
        Self::open_with(dir, config)
    }

    /// [`Checkpoint::open`] with a config given instead of `config.json`.
    pub fn open_with(dir: impl AsRef<Path>, config: Qwen3VlConfig) -> Result<Checkpoint> {
        let dir = dir.as_ref();
        config.validate()?;
        let what = "a checkpoint directory";
        // Errors name the directory, sharded or not.
        let shards = files::Shards::dir(dir, SINGLE_FILE, INDEX_FILE, what)?.named(dir);
        let expected = schema(&config);
        let ckpt = shards.check(&qwen_schema(&expected))?;
        Ok(Checkpoint {
            dir: dir.to_path_buf(),
            config,
            ckpt,
        })
    }

    /// The checks of [`Checkpoint::open`] on parsed shard headers (`dir`
    /// names the checkpoint in errors): every [`schema`] tensor present once,
    /// of its shape and a float dtype; nothing else but [`IGNORED`]; the
    /// shard index (when given) agreeing with the shards. No file access.
    pub fn check_headers(
        dir: &Path,
        cfg: &Qwen3VlConfig,
        headers: &[Header],
        weight_map: Option<&BTreeMap<String, String>>,
    ) -> Result<Vec<TensorInfo>> {
        let expected = schema(cfg);
        files::check_headers(dir, headers, weight_map, &qwen_schema(&expected))
    }

    /// Check this checkpoint's tensors against `cfg`'s schema (a config other
    /// than its own `config.json`, e.g. a preset).
    pub fn check_schema(&self, cfg: &Qwen3VlConfig) -> Result<()> {
        let expected = schema(cfg);
        self.ckpt.check_schema(&qwen_schema(&expected))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn config(&self) -> &Qwen3VlConfig {
        &self.config
    }
}

/// The shared reader: `shards()`, `tensors()` (in [`schema`] order),
/// `info(name)`, `read_bytes(name)`, `read_f32(name)`.
impl std::ops::Deref for Checkpoint {
    type Target = files::Checkpoint;

    fn deref(&self) -> &files::Checkpoint {
        &self.ckpt
    }
}

/// The Qwen3-VL schema of `expected` for the shared reader.
fn qwen_schema(expected: &[(String, Vec<usize>)]) -> files::Schema<'_> {
    files::Schema {
        tensors: expected,
        ignored: IGNORED,
        name: SCHEMA,
    }
}

/// The CPU reference's weights.
pub type HostWeights = Qwen3VlWeights<HostTensor>;

/// [`Checkpoint::check_schema`] as a function.
pub fn check_schema(cfg: &Qwen3VlConfig, ck: &Checkpoint) -> Result<()> {
    ck.check_schema(cfg)
}

/// Read every tensor of `ck` into host f32 tensors (fine for test-sized
/// checkpoints; the 2B model is ~8.5 GB at f32).
pub fn load_host(ck: &Checkpoint) -> Result<HostWeights> {
    build(ck.config(), &mut ck.host_get())
}
