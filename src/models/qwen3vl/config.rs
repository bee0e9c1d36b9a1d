//! Qwen3-VL configuration: the checkpoint's `config.json` as transformers
//! (5.x, `configuration_qwen3_vl.py`) writes it.
//!
//! ```text
//! { image_token_id, video_token_id, vision_start_token_id, vision_end_token_id,
//!   tie_word_embeddings,
//!   vision_config: { depth, hidden_size, hidden_act, intermediate_size, num_heads,
//!                    in_channels, patch_size, temporal_patch_size, spatial_merge_size,
//!                    out_hidden_size, num_position_embeddings, deepstack_visual_indexes,
//!                    rope_parameters: { rope_type: "axial", rope_theta } },
//!   text_config:   { vocab_size, hidden_size, intermediate_size, num_hidden_layers,
//!                    num_attention_heads, num_key_value_heads, head_dim, hidden_act,
//!                    rms_norm_eps, attention_bias, tie_word_embeddings,
//!                    rope_parameters: { rope_type: "default", rope_theta,
//!                                       mrope_section: [t, h, w], mrope_interleaved } } }
//! ```
//!
//! Reading follows transformers: a missing field takes the config class's
//! default (the values of [`VisionConfig::transformers_default`] and
//! [`TextConfig::transformers_default`]); keys this engine does not use
//! (`architectures`, `dtype`, `initializer_range`, ...) are ignored. The
//! rotary parameters may sit under `rope_parameters` (what 5.x writes) or under
//! the older `rope_scaling` with `rope_theta` beside it (what the published
//! Qwen3-VL checkpoints carry): as in `convert_rope_params_to_dict`, a
//! non-empty `rope_scaling` replaces `rope_parameters` and a `rope_theta` next
//! to them fills in a missing `rope_parameters.rope_theta`. The vision
//! attribute aliases `num_attention_heads` (= `num_heads`) and
//! `num_hidden_layers` (= `depth`) are accepted. Errors are
//! [`Error::Config`] naming the field by its dotted path
//! (`text_config.rope_parameters.mrope_section`).
//!
//! Supported: vision `hidden_act` `gelu_pytorch_tanh`, text `silu`; rope types
//! `axial` (vision) and `default` (text: interleaved mRoPE, which is what
//! Qwen3-VL always does whatever `mrope_interleaved` says); images only (video
//! tokens are rejected by the forward).

use serde::de::DeserializeOwned;
use serde_json::{json, Map, Value};

use crate::models::ewam::bounds::{MAX_DIM, MAX_ELEMENTS};
use crate::{Error, Result};

/// Largest vocabulary accepted (2^20; Qwen's is 151936).
pub const MAX_VOCAB: usize = 1 << 20;

/// Embedding rows of the demo presets: `assets/qwen3vl-tokenizer.json`'s
/// 422 tokens rounded up.
pub const DEMO_VOCAB: usize = 512;

/// Preset names accepted by [`Qwen3VlConfig::preset`].
pub const PRESETS: &[&str] = &["tiny", "small", "paper"];

/// The vision tower (`Qwen3VLVisionModel`).
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// Number of vision blocks.
    pub depth: usize,
    pub hidden_size: usize,
    /// `gelu_pytorch_tanh` (the only one supported).
    pub hidden_act: String,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub in_channels: usize,
    /// Spatial patch side P.
    pub patch_size: usize,
    /// Temporal patch length T.
    pub temporal_patch_size: usize,
    /// Merge side m: m x m patches become one LLM token.
    pub spatial_merge_size: usize,
    /// Width of the merger outputs (= the text hidden size).
    pub out_hidden_size: usize,
    /// Learned position embeddings, a square S x S grid.
    pub num_position_embeddings: usize,
    /// Blocks whose outputs feed the DeepStack mergers, in merger order.
    pub deepstack_visual_indexes: Vec<usize>,
    /// Base of the 2D vision rotary embedding.
    pub rope_theta: f64,
}

/// The language model (`Qwen3VLTextModel`).
#[derive(Debug, Clone, PartialEq)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    /// `silu` (the only one supported).
    pub hidden_act: String,
    pub rms_norm_eps: f64,
    /// Biases on q/k/v/o projections.
    pub attention_bias: bool,
    pub rope_theta: f64,
    /// Frequencies per axis (t, h, w); sums to `head_dim / 2`.
    pub mrope_section: [usize; 3],
}

/// A whole Qwen3-VL checkpoint's configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Qwen3VlConfig {
    pub vision: VisionConfig,
    pub text: TextConfig,
    /// `<|image_pad|>`.
    pub image_token_id: u32,
    /// `<|video_pad|>` (videos are not supported; kept for `to_json`).
    pub video_token_id: u32,
    /// `<|vision_start|>`.
    pub vision_start_token_id: u32,
    /// `<|vision_end|>`.
    pub vision_end_token_id: u32,
    /// Whether `lm_head` shares `embed_tokens` (the engine never reads `lm_head`).
    pub tie_word_embeddings: bool,
}

/// One JSON object read field by field: missing fields take defaults,
/// unknown ones are ignored, errors name the dotted path.
struct Obj<'a> {
    path: String,
    map: Option<&'a Map<String, Value>>,
}

impl<'a> Obj<'a> {
    /// `v` at `path`; `None` (field absent) reads as an empty object.
    fn new(path: impl Into<String>, v: Option<&'a Value>) -> Result<Self> {
        let path = path.into();
        match v {
            None | Some(Value::Null) => Ok(Obj { path, map: None }),
            Some(Value::Object(map)) => Ok(Obj {
                path,
                map: Some(map),
            }),
            Some(other) => Err(Error::config(
                if path.is_empty() { "(root)" } else { &path },
                format!("expected a JSON object, got {other}"),
            )),
        }
    }

    fn field(&self, name: &str) -> String {
        if self.path.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.path)
        }
    }

    fn raw(&self, name: &str) -> Option<&'a Value> {
        self.map.and_then(|m| m.get(name))
    }

    /// Field `name` (or the first present of `aliases`), else `default`.
    /// A JSON `null` reads as absent.
    fn get<T: DeserializeOwned>(&self, name: &str, aliases: &[&str], default: T) -> Result<T> {
        for key in std::iter::once(&name).chain(aliases) {
            match self.raw(key) {
                None | Some(Value::Null) => continue,
                Some(v) => {
                    return serde_json::from_value(v.clone())
                        .map_err(|e| Error::config(self.field(key), format!("{e} (got {v})")))
                }
            }
        }
        Ok(default)
    }

    fn child(&self, name: &str) -> Result<Obj<'a>> {
        Obj::new(self.field(name), self.raw(name))
    }
}

impl VisionConfig {
    /// `Qwen3VLVisionConfig()`'s defaults (what a missing field reads as).
    pub fn transformers_default() -> VisionConfig {
        VisionConfig {
            depth: 27,
            hidden_size: 1152,
            hidden_act: "gelu_pytorch_tanh".into(),
            intermediate_size: 4304,
            num_heads: 16,
            in_channels: 3,
            patch_size: 16,
            temporal_patch_size: 2,
            spatial_merge_size: 2,
            out_hidden_size: 3584,
            num_position_embeddings: 2304,
            deepstack_visual_indexes: vec![8, 16, 24],
            rope_theta: 10_000.0,
        }
    }

    /// Per-head width of the vision attention.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads.max(1)
    }

    /// Features of one patch row of `pixel_values`: `in_channels * T * P * P`,
    /// in (channel, t, p, q) order: the width of the patch-embedding GEMM.
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// Patches per merged token, `m * m`.
    pub fn merge_unit(&self) -> usize {
        self.spatial_merge_size * self.spatial_merge_size
    }

    /// Width of a merger's input, `m * m * hidden_size`.
    pub fn merged_dim(&self) -> usize {
        self.merge_unit() * self.hidden_size
    }

    /// Side S of the learned position-embedding grid (`sqrt(num_position_embeddings)`).
    pub fn grid_side(&self) -> usize {
        let mut s = (self.num_position_embeddings as f64).sqrt() as usize;
        while s * s > self.num_position_embeddings {
            s -= 1;
        }
        while (s + 1) * (s + 1) <= self.num_position_embeddings {
            s += 1;
        }
        s
    }

    fn from_obj(o: &Obj) -> Result<VisionConfig> {
        let d = VisionConfig::transformers_default();
        let rope = o.child("rope_parameters")?;
        let rope_type: String = rope.get("rope_type", &[], "axial".to_string())?;
        if rope_type != "axial" {
            return Err(Error::config(
                rope.field("rope_type"),
                format!(
                    "{rope_type:?} is not supported (the vision rotary embedding is \"axial\")"
                ),
            ));
        }
        let outer_theta: f64 = o.get("rope_theta", &[], d.rope_theta)?;
        Ok(VisionConfig {
            depth: o.get("depth", &["num_hidden_layers"], d.depth)?,
            hidden_size: o.get("hidden_size", &[], d.hidden_size)?,
            hidden_act: o.get("hidden_act", &[], d.hidden_act)?,
            intermediate_size: o.get("intermediate_size", &[], d.intermediate_size)?,
            num_heads: o.get("num_heads", &["num_attention_heads"], d.num_heads)?,
            in_channels: o.get("in_channels", &[], d.in_channels)?,
            patch_size: o.get("patch_size", &[], d.patch_size)?,
            temporal_patch_size: o.get("temporal_patch_size", &[], d.temporal_patch_size)?,
            spatial_merge_size: o.get("spatial_merge_size", &[], d.spatial_merge_size)?,
            out_hidden_size: o.get("out_hidden_size", &[], d.out_hidden_size)?,
            num_position_embeddings: o.get(
                "num_position_embeddings",
                &[],
                d.num_position_embeddings,
            )?,
            deepstack_visual_indexes: o.get(
                "deepstack_visual_indexes",
                &[],
                d.deepstack_visual_indexes,
            )?,
            rope_theta: rope.get("rope_theta", &[], outer_theta)?,
        })
    }

    fn to_value(&self) -> Value {
        json!({
            "model_type": "qwen3_vl_vision",
            "depth": self.depth,
            "hidden_size": self.hidden_size,
            "hidden_act": self.hidden_act,
            "intermediate_size": self.intermediate_size,
            "num_heads": self.num_heads,
            "in_channels": self.in_channels,
            "patch_size": self.patch_size,
            "temporal_patch_size": self.temporal_patch_size,
            "spatial_merge_size": self.spatial_merge_size,
            "out_hidden_size": self.out_hidden_size,
            "num_position_embeddings": self.num_position_embeddings,
            "deepstack_visual_indexes": self.deepstack_visual_indexes,
            "initializer_range": 0.02,
            "rope_parameters": { "rope_type": "axial", "rope_theta": self.rope_theta },
        })
    }
}

impl TextConfig {
    /// `Qwen3VLTextConfig()`'s defaults (what a missing field reads as).
    pub fn transformers_default() -> TextConfig {
        TextConfig {
            vocab_size: 151_936,
            hidden_size: 4096,
            intermediate_size: 22016,
            num_hidden_layers: 32,
            num_attention_heads: 32,
            num_key_value_heads: 32,
            head_dim: 128,
            hidden_act: "silu".into(),
            rms_norm_eps: 1e-6,
            attention_bias: false,
            rope_theta: 500_000.0,
            mrope_section: [24, 20, 20],
        }
    }

    /// Query heads per key/value head.
    pub fn kv_groups(&self) -> usize {
        self.num_attention_heads / self.num_key_value_heads.max(1)
    }

    /// Width of the queries, `num_attention_heads * head_dim`.
    pub fn q_dim(&self) -> usize {
        self.num_attention_heads * self.head_dim
    }

    /// Width of the keys and values, `num_key_value_heads * head_dim`.
    pub fn kv_dim(&self) -> usize {
        self.num_key_value_heads * self.head_dim
    }

    fn from_obj(o: &Obj) -> Result<TextConfig> {
        let d = TextConfig::transformers_default();
        // convert_rope_params_to_dict: a non-empty rope_scaling wins.
        let scaling = o.child("rope_scaling")?;
        let rope = match scaling.map {
            Some(m) if !m.is_empty() => scaling,
            _ => o.child("rope_parameters")?,
        };
        let rope_type: String = rope.get("rope_type", &["type"], "default".to_string())?;
        if rope_type != "default" {
            return Err(Error::config(
                rope.field("rope_type"),
                format!("{rope_type:?} is not supported (only \"default\" mRoPE)"),
            ));
        }
        let outer_theta: f64 = o.get("rope_theta", &[], d.rope_theta)?;
        let heads: usize = o.get("num_attention_heads", &[], d.num_attention_heads)?;
        // The dataclass default is 32; an explicit null means "= heads".
        let kv = match o.raw("num_key_value_heads") {
            Some(Value::Null) => heads,
            _ => o.get("num_key_value_heads", &[], d.num_key_value_heads)?,
        };
        Ok(TextConfig {
            vocab_size: o.get("vocab_size", &[], d.vocab_size)?,
            hidden_size: o.get("hidden_size", &[], d.hidden_size)?,
            intermediate_size: o.get("intermediate_size", &[], d.intermediate_size)?,
            num_hidden_layers: o.get("num_hidden_layers", &[], d.num_hidden_layers)?,
            num_attention_heads: heads,
            num_key_value_heads: kv,
            head_dim: o.get("head_dim", &[], d.head_dim)?,
            hidden_act: o.get("hidden_act", &[], d.hidden_act)?,
            rms_norm_eps: o.get("rms_norm_eps", &[], d.rms_norm_eps)?,
            attention_bias: o.get("attention_bias", &[], d.attention_bias)?,
            rope_theta: rope.get("rope_theta", &[], outer_theta)?,
            mrope_section: rope.get("mrope_section", &[], d.mrope_section)?,
        })
    }

    fn to_value(&self, tie: bool) -> Value {
        json!({
            "model_type": "qwen3_vl_text",
            "vocab_size": self.vocab_size,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_hidden_layers": self.num_hidden_layers,
            "num_attention_heads": self.num_attention_heads,
            "num_key_value_heads": self.num_key_value_heads,
            "head_dim": self.head_dim,
            "hidden_act": self.hidden_act,
            "rms_norm_eps": self.rms_norm_eps,
            "attention_bias": self.attention_bias,
            "attention_dropout": 0.0,
            "initializer_range": 0.02,
            "max_position_embeddings": 262_144,
            "tie_word_embeddings": tie,
            "use_cache": true,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": self.rope_theta,
                "mrope_section": self.mrope_section,
                "mrope_interleaved": true,
            },
        })
    }
}

impl Qwen3VlConfig {
    /// Parse a `config.json` (no validation; see [`Qwen3VlConfig::validate`]).
    pub fn from_json(text: &str) -> Result<Qwen3VlConfig> {
        let root: Value = serde_json::from_str(text)
            .map_err(|e| Error::config("(root)", format!("not valid JSON: {e}")))?;
        let r = Obj::new("", Some(&root))?;
        let model_type: String = r.get("model_type", &[], "qwen3_vl".to_string())?;
        if model_type != "qwen3_vl" {
            return Err(Error::config(
                "model_type",
                format!("{model_type:?}: not a Qwen3-VL checkpoint (expected \"qwen3_vl\")"),
            ));
        }
        let text_obj = r.child("text_config")?;
        let tie_default: bool = text_obj.get("tie_word_embeddings", &[], false)?;
        Ok(Qwen3VlConfig {
            vision: VisionConfig::from_obj(&r.child("vision_config")?)?,
            text: TextConfig::from_obj(&text_obj)?,
            image_token_id: r.get("image_token_id", &[], 151_655)?,
            video_token_id: r.get("video_token_id", &[], 151_656)?,
            vision_start_token_id: r.get("vision_start_token_id", &[], 151_652)?,
            vision_end_token_id: r.get("vision_end_token_id", &[], 151_653)?,
            tie_word_embeddings: r.get("tie_word_embeddings", &[], tie_default)?,
        })
    }

    /// Parse and validate.
    pub fn from_json_validated(text: &str) -> Result<Qwen3VlConfig> {
        let c = Self::from_json(text)?;
        c.validate()?;
        Ok(c)
    }

    /// Read, parse and validate `path` (a checkpoint's `config.json`); errors
    /// name the file.
    pub fn load(path: &std::path::Path) -> Result<Qwen3VlConfig> {
        let text = crate::files::read_to_string(path)?;
        Self::from_json_validated(&text).map_err(|e| match e {
            Error::Config { field, message } => Error::Config {
                field,
                message: format!("{message} (in {})", path.display()),
            },
            other => other,
        })
    }

    /// A `config.json` that transformers' `Qwen3VLConfig.from_pretrained`
    /// loads into this configuration (5.x layout, `rope_parameters`).
    pub fn to_json(&self) -> String {
        let v = json!({
            "architectures": ["Qwen3VLForConditionalGeneration"],
            "model_type": "qwen3_vl",
            "dtype": "float32",
            "image_token_id": self.image_token_id,
            "video_token_id": self.video_token_id,
            "vision_start_token_id": self.vision_start_token_id,
            "vision_end_token_id": self.vision_end_token_id,
            "tie_word_embeddings": self.tie_word_embeddings,
            "text_config": self.text.to_value(self.tie_word_embeddings),
            "vision_config": self.vision.to_value(),
        });
        serde_json::to_string_pretty(&v).expect("a JSON value always serialises")
    }

    /// A preset by name (see [`PRESETS`]).
    pub fn preset(name: &str) -> Result<Qwen3VlConfig> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::arg(
                "qwen3vl preset",
                "name",
                format!("{name:?} is not one of {PRESETS:?}"),
            )),
        }
    }

    /// Qwen3-VL-2B (`Qwen/Qwen3-VL-2B-Instruct`).
    pub fn paper() -> Qwen3VlConfig {
        Qwen3VlConfig {
            vision: VisionConfig {
                depth: 24,
                hidden_size: 1024,
                hidden_act: "gelu_pytorch_tanh".into(),
                intermediate_size: 4096,
                num_heads: 16,
                in_channels: 3,
                patch_size: 16,
                temporal_patch_size: 2,
                spatial_merge_size: 2,
                out_hidden_size: 2048,
                num_position_embeddings: 2304,
                deepstack_visual_indexes: vec![5, 11, 17],
                rope_theta: 10_000.0,
            },
            text: TextConfig {
                vocab_size: 151_936,
                hidden_size: 2048,
                intermediate_size: 6144,
                num_hidden_layers: 28,
                num_attention_heads: 16,
                num_key_value_heads: 8,
                head_dim: 128,
                hidden_act: "silu".into(),
                rms_norm_eps: 1e-6,
                attention_bias: false,
                rope_theta: 5_000_000.0,
                mrope_section: [24, 20, 20],
            },
            image_token_id: 151_655,
            video_token_id: 151_656,
            vision_start_token_id: 151_652,
            vision_end_token_id: 151_653,
            tie_word_embeddings: true,
        }
    }

    /// The paper's towers with the vocabulary and special tokens of
    /// `assets/qwen3vl-tokenizer.json` (415 BPE tokens, specials 415..=421,
    /// 512 embedding rows), the base of the demo presets.
    fn demo_base() -> Qwen3VlConfig {
        let p = Self::paper();
        Qwen3VlConfig {
            text: TextConfig {
                vocab_size: DEMO_VOCAB,
                ..p.text
            },
            image_token_id: 420,
            video_token_id: 421,
            vision_start_token_id: 418,
            vision_end_token_id: 419,
            ..p
        }
    }

    /// A few-layer model with the paper's patching (P = 16, T = 2, m = 2)
    /// and the demo tokenizer's vocabulary, as wide and deep as the `tiny`
    /// policy's VL stream (`vl.dim` 40, 2 source layers).
    pub fn tiny() -> Qwen3VlConfig {
        let p = Self::demo_base();
        Qwen3VlConfig {
            vision: VisionConfig {
                depth: 2,
                hidden_size: 32,
                intermediate_size: 64,
                num_heads: 2,
                out_hidden_size: 40,
                num_position_embeddings: 64,
                deepstack_visual_indexes: vec![0],
                ..p.vision.clone()
            },
            text: TextConfig {
                hidden_size: 40,
                intermediate_size: 96,
                num_hidden_layers: 2,
                num_attention_heads: 2,
                num_key_value_heads: 1,
                head_dim: 20,
                mrope_section: [4, 3, 3],
                ..p.text.clone()
            },
            ..p
        }
    }

    /// A mid-sized model (the paper's patching, the demo tokenizer's
    /// vocabulary), as wide and deep as the `small` policy's VL stream
    /// (`vl.dim` 512, 8 source layers).
    pub fn small() -> Qwen3VlConfig {
        let p = Self::demo_base();
        Qwen3VlConfig {
            vision: VisionConfig {
                depth: 4,
                hidden_size: 256,
                intermediate_size: 1024,
                num_heads: 4,
                out_hidden_size: 512,
                deepstack_visual_indexes: vec![1, 2, 3],
                ..p.vision.clone()
            },
            text: TextConfig {
                hidden_size: 512,
                intermediate_size: 1536,
                num_hidden_layers: 8,
                num_attention_heads: 8,
                num_key_value_heads: 4,
                head_dim: 64,
                mrope_section: [12, 10, 10],
                ..p.text.clone()
            },
            ..p
        }
    }
}

fn positive(field: &str, v: usize, max: usize) -> Result<()> {
    if v == 0 || v > max {
        return Err(Error::config(
            field,
            format!("must be in 1..={max}, got {v}"),
        ));
    }
    Ok(())
}

fn finite_positive(field: &str, v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        return Err(Error::config(
            field,
            format!("must be finite and > 0, got {v}"),
        ));
    }
    Ok(())
}

fn divisible(field: &str, v: usize, by_field: &str, by: usize) -> Result<()> {
    if v % by != 0 {
        return Err(Error::config(
            field,
            format!("{v} is not divisible by {by_field} = {by}"),
        ));
    }
    Ok(())
}

/// `a * b * ...` under [`MAX_ELEMENTS`] (one tensor's elements), naming `field`.
fn elements(field: &str, what: &str, dims: &[usize]) -> Result<()> {
    let n = dims
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
        .filter(|&n| n <= MAX_ELEMENTS);
    match n {
        Some(_) => Ok(()),
        None => Err(Error::config(
            field,
            format!("{what} {dims:?} has over {MAX_ELEMENTS} elements"),
        )),
    }
}

impl VisionConfig {
    /// Check the vision fields (paths under `vision_config`).
    pub fn validate(&self) -> Result<()> {
        let f = |n: &str| format!("vision_config.{n}");
        positive(&f("depth"), self.depth, MAX_DIM)?;
        positive(&f("hidden_size"), self.hidden_size, MAX_DIM)?;
        positive(&f("intermediate_size"), self.intermediate_size, MAX_DIM)?;
        positive(&f("num_heads"), self.num_heads, MAX_DIM)?;
        positive(&f("in_channels"), self.in_channels, 64)?;
        positive(&f("patch_size"), self.patch_size, 1024)?;
        positive(&f("temporal_patch_size"), self.temporal_patch_size, 64)?;
        positive(&f("spatial_merge_size"), self.spatial_merge_size, 64)?;
        positive(&f("out_hidden_size"), self.out_hidden_size, MAX_DIM)?;
        positive(
            &f("num_position_embeddings"),
            self.num_position_embeddings,
            MAX_DIM * 16,
        )?;
        if self.hidden_act != "gelu_pytorch_tanh" {
            return Err(Error::config(
                f("hidden_act"),
                format!(
                    "{:?} is not supported (only \"gelu_pytorch_tanh\")",
                    self.hidden_act
                ),
            ));
        }
        divisible(
            &f("hidden_size"),
            self.hidden_size,
            &f("num_heads"),
            self.num_heads,
        )?;
        if self.head_dim() % 4 != 0 {
            return Err(Error::config(
                f("hidden_size"),
                format!(
                    "head_dim = hidden_size / num_heads = {} must be a multiple of 4 (2D rotary: \
                     head_dim/4 frequencies per axis)",
                    self.head_dim()
                ),
            ));
        }
        let s = self.grid_side();
        if s * s != self.num_position_embeddings {
            return Err(Error::config(
                f("num_position_embeddings"),
                format!("{} is not a square", self.num_position_embeddings),
            ));
        }
        for (i, &d) in self.deepstack_visual_indexes.iter().enumerate() {
            if d >= self.depth {
                return Err(Error::config(
                    f("deepstack_visual_indexes"),
                    format!("entry {i} is {d}, outside the {} blocks", self.depth),
                ));
            }
            if self.deepstack_visual_indexes[..i].contains(&d) {
                return Err(Error::config(
                    f("deepstack_visual_indexes"),
                    format!("entry {i} ({d}) repeats an earlier entry"),
                ));
            }
        }
        finite_positive(&f("rope_theta"), self.rope_theta)?;
        elements(
            &f("patch_size"),
            "patch embedding",
            &[self.hidden_size, self.patch_dim()],
        )?;
        elements(
            &f("intermediate_size"),
            "fc1",
            &[self.intermediate_size, self.hidden_size],
        )?;
        elements(
            &f("spatial_merge_size"),
            "merger fc1",
            &[self.merged_dim(), self.merged_dim()],
        )
    }
}

impl TextConfig {
    /// Check the text fields (paths under `text_config`).
    pub fn validate(&self) -> Result<()> {
        let f = |n: &str| format!("text_config.{n}");
        positive(&f("vocab_size"), self.vocab_size, MAX_VOCAB)?;
        positive(&f("hidden_size"), self.hidden_size, MAX_DIM)?;
        positive(&f("intermediate_size"), self.intermediate_size, MAX_DIM * 4)?;
        positive(&f("num_hidden_layers"), self.num_hidden_layers, 1024)?;
        positive(&f("num_attention_heads"), self.num_attention_heads, 1024)?;
        positive(&f("num_key_value_heads"), self.num_key_value_heads, 1024)?;
        positive(&f("head_dim"), self.head_dim, 4096)?;
        if self.hidden_act != "silu" {
            return Err(Error::config(
                f("hidden_act"),
                format!("{:?} is not supported (only \"silu\")", self.hidden_act),
            ));
        }
        divisible(
            &f("num_attention_heads"),
            self.num_attention_heads,
            &f("num_key_value_heads"),
            self.num_key_value_heads,
        )?;
        if self.head_dim % 2 != 0 {
            return Err(Error::config(
                f("head_dim"),
                format!("must be even (rotate-half), got {}", self.head_dim),
            ));
        }
        finite_positive(&f("rms_norm_eps"), self.rms_norm_eps)?;
        let rope = "text_config.rope_parameters";
        finite_positive(&format!("{rope}.rope_theta"), self.rope_theta)?;
        let [t, h, w] = self.mrope_section;
        if t + h + w != self.head_dim / 2 {
            return Err(Error::config(
                format!("{rope}.mrope_section"),
                format!(
                    "{:?} sums to {}, expected head_dim / 2 = {}",
                    self.mrope_section,
                    t + h + w,
                    self.head_dim / 2
                ),
            ));
        }
        elements(
            &f("vocab_size"),
            "embed_tokens",
            &[self.vocab_size, self.hidden_size],
        )?;
        elements(
            &f("intermediate_size"),
            "gate_proj",
            &[self.intermediate_size, self.hidden_size],
        )?;
        elements(
            &f("num_attention_heads"),
            "q_proj",
            &[self.q_dim(), self.hidden_size],
        )
    }
}

impl Qwen3VlConfig {
    /// Check every field and the links between the towers; the error names
    /// the first offending field.
    pub fn validate(&self) -> Result<()> {
        self.vision.validate()?;
        self.text.validate()?;
        if self.vision.out_hidden_size != self.text.hidden_size {
            return Err(Error::config(
                "vision_config.out_hidden_size",
                format!(
                    "{} differs from text_config.hidden_size = {} (image features replace token \
                     embeddings)",
                    self.vision.out_hidden_size, self.text.hidden_size
                ),
            ));
        }
        let k = self.vision.deepstack_visual_indexes.len();
        if k > self.text.num_hidden_layers {
            return Err(Error::config(
                "vision_config.deepstack_visual_indexes",
                format!(
                    "{k} DeepStack features but only {} decoder layers to add them after",
                    self.text.num_hidden_layers
                ),
            ));
        }
        let vocab = self.text.vocab_size;
        for (name, id) in [
            ("image_token_id", self.image_token_id),
            ("video_token_id", self.video_token_id),
            ("vision_start_token_id", self.vision_start_token_id),
            ("vision_end_token_id", self.vision_end_token_id),
        ] {
            if id as usize >= vocab {
                return Err(Error::config(
                    name,
                    format!("{id} is outside the vocabulary (text_config.vocab_size = {vocab})"),
                ));
            }
        }
        Ok(())
    }
}
