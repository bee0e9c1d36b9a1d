//! Model configuration (SPEC section 2), stored as JSON in the weights file's
//! safetensors metadata under `ewam.config`.
//!
//! The JSON field names are exactly those of the fixtures:
//!
//! ```text
//! { layers, heads, head_dim, eps, rope_theta,
//!   video:  { dim, ffn_dim, latent_channels, patch: [pt, ph, pw], cond_frames,
//!             future_frames, latent_height, latent_width, freq_dim, shift,
//!             condition_attention: "isolated" | "full", cross_attn, text_dim },
//!   action: { dim, ffn_dim, action_dim, chunk, state_dim, registers, freq_dim,
//!             shift, rope: "1d" | "none", phase_head_dim },
//!   vl:     { dim, source_layers, layer_map: [layers], rope: "none" | "1d" },
//!   attention_mask: "asymmetric" | "bidirectional",     (optional)
//!   subtask: { layers, heads, kv_heads, head_dim, ffn_dim, eps, rope_theta,
//!              max_tokens, start_token, end_tokens: [ids] } }   (optional, SPEC section 12)
//! ```
//!
//! Every field is required (but `attention_mask`, whose absence is SPEC's
//! default `"asymmetric"`; it is written only when `"bidirectional"`, so
//! the files of asymmetric models stay byte-identical) and unknown fields
//! are rejected, so a typo cannot
//! silently fall back to a default. Parse errors and [`Config::validate`] both
//! return [`Error::Config`] naming the field by its dotted path
//! (`video.latent_height`).
//!
//! Token counts: a latent frame has `(latent_height/ph) * (latent_width/pw)`
//! tokens; the condition has `cond_frames/pt` token frames, the future
//! `future_frames/pt`; the action stream has `1 + chunk + registers` tokens.

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::{Map, Value};

use crate::{Error, Result};

/// Which keys the video condition frames attend to (SPEC section 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum ConditionAttention {
    /// Condition queries read condition keys only (step-invariant, cacheable).
    #[serde(rename = "isolated")]
    Isolated,
    /// Condition queries read condition and future keys.
    #[serde(rename = "full")]
    Full,
}

/// The joint attention's mask (SPEC sections 2, 4 and 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
pub enum AttentionMask {
    /// SPEC section 4's table: the VL stream reads VL keys only and is
    /// computed once per call; video queries never read action or VL keys.
    #[default]
    #[serde(rename = "asymmetric")]
    Asymmetric,
    /// The paper's ablation (SPEC section 8): every query row of every
    /// stream reads every key, so the VL stream and the condition frame run
    /// in every step's joint attention (`video.condition_attention` has no
    /// effect then).
    #[serde(rename = "bidirectional")]
    Bidirectional,
}

impl AttentionMask {
    pub const NAMES: [&'static str; 2] = ["asymmetric", "bidirectional"];

    pub fn parse(s: &str) -> Option<AttentionMask> {
        match s {
            "asymmetric" => Some(AttentionMask::Asymmetric),
            "bidirectional" => Some(AttentionMask::Bidirectional),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AttentionMask::Asymmetric => "asymmetric",
            AttentionMask::Bidirectional => "bidirectional",
        }
    }

    pub fn is_asymmetric(&self) -> bool {
        *self == AttentionMask::Asymmetric
    }
}

/// Positional encoding of the action stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum ActionRope {
    /// rope1d over positions 0..n-1 of the action stream.
    #[serde(rename = "1d")]
    OneD,
    #[serde(rename = "none")]
    None,
}

/// Positional encoding of the VL stream (every preset uses `none`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum VlRope {
    #[serde(rename = "none")]
    None,
    /// rope1d over the VL token index 0..N-1 (see docs/DECISIONS.md).
    #[serde(rename = "1d")]
    OneD,
}

/// The video expert (a Wan2.2 block stack).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VideoConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub latent_channels: usize,
    /// `[pt, ph, pw]`.
    pub patch: [usize; 3],
    pub cond_frames: usize,
    pub future_frames: usize,
    pub latent_height: usize,
    pub latent_width: usize,
    pub freq_dim: usize,
    pub shift: f64,
    pub condition_attention: ConditionAttention,
    pub cross_attn: bool,
    pub text_dim: usize,
}

/// The action expert.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ActionConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub action_dim: usize,
    pub chunk: usize,
    pub state_dim: usize,
    pub registers: usize,
    pub freq_dim: usize,
    pub shift: f64,
    pub rope: ActionRope,
    /// Hidden width of the phase head; 0 = no phase head (phase output 0).
    pub phase_head_dim: usize,
}

/// The VL stream fed with the hidden states of an external VLM.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VlConfig {
    pub dim: usize,
    pub source_layers: usize,
    /// `layer_map[l]`: the source hidden state read by block l.
    pub layer_map: Vec<usize>,
    pub rope: VlRope,
}

/// The subtask decoder of post-trained checkpoints (SPEC section 12): its
/// width is `vl.dim`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SubtaskConfig {
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub ffn_dim: usize,
    pub eps: f64,
    pub rope_theta: f64,
    pub max_tokens: usize,
    pub start_token: u32,
    pub end_tokens: Vec<u32>,
}

/// The subtask decoder's token embedding and (tied) output head in a
/// policy file (optional: else the VL checkpoint's, SPEC section 12).
pub const SUBTASK_EMBED: &str = "subtask.embed_tokens.weight";

/// The decoder's output head when it differs from [`SUBTASK_EMBED`]: a
/// device-side name only (an untied Qwen3-VL checkpoint's `lm_head.weight`
/// attached by [`crate::models::ewam::Engine::attach_vl`]), never read from
/// a policy file.
pub const SUBTASK_HEAD: &str = "subtask.lm_head.weight";

/// Most tokens a subtask decoder may generate per call (SPEC section 12's
/// preset asks for 24).
pub const MAX_SUBTASK_TOKENS: usize = 4096;

impl SubtaskConfig {
    /// SPEC section 12's sizes (the paper preset's decoder).
    pub fn paper() -> SubtaskConfig {
        SubtaskConfig {
            layers: 2,
            heads: 16,
            kv_heads: 8,
            head_dim: 128,
            ffn_dim: 6144,
            eps: 1e-6,
            rope_theta: 1_000_000.0,
            max_tokens: 24,
            start_token: 151_644,
            end_tokens: vec![151_645, 151_643],
        }
    }

    /// The decoder `ewam init-weights --subtask` adds to a preset: SPEC 12's
    /// sizes for `paper` (Qwen3-VL's vocabulary), a narrow two-layer one for
    /// `tiny` and `small` with the ids of the demo tokenizer
    /// (`assets/qwen3vl-tokenizer.json`: `<|im_start|>` 416, `<|im_end|>`
    /// 417, `<|endoftext|>` 415).
    pub fn preset(preset: &str, vl_dim: usize) -> SubtaskConfig {
        if preset == "paper" {
            return SubtaskConfig::paper();
        }
        let (heads, head_dim) = if preset == "tiny" { (4, 16) } else { (8, 32) };
        SubtaskConfig {
            layers: 2,
            heads,
            kv_heads: heads / 2,
            head_dim,
            ffn_dim: 3 * vl_dim,
            eps: 1e-6,
            rope_theta: 1_000_000.0,
            max_tokens: 12,
            start_token: 416,
            end_tokens: vec![417, 415],
        }
    }

    /// Check that an embedding of `vocab` tokens (from `source`) holds
    /// the start and end tokens; the error names the field.
    pub fn check_vocab(&self, vocab: usize, source: &str) -> Result<()> {
        let bad = |field: &str, id: u32| {
            Error::config(
                format!("subtask.{field}"),
                format!("{id} is outside the vocabulary of {vocab} tokens of {source}"),
            )
        };
        if self.start_token as usize >= vocab {
            return Err(bad("start_token", self.start_token));
        }
        if let Some(&e) = self.end_tokens.iter().find(|&&e| e as usize >= vocab) {
            return Err(bad("end_tokens", e));
        }
        Ok(())
    }

    /// Check every field; the error names it (`subtask.kv_heads`).
    pub fn validate(&self) -> Result<()> {
        let f = |n: &str| format!("subtask.{n}");
        for (name, v, max) in [
            ("layers", self.layers, 256),
            ("heads", self.heads, 1024),
            ("kv_heads", self.kv_heads, 1024),
            ("head_dim", self.head_dim, 1024),
            ("ffn_dim", self.ffn_dim, 1 << 20),
            ("max_tokens", self.max_tokens, MAX_SUBTASK_TOKENS),
        ] {
            if v == 0 || v > max {
                return Err(Error::config(f(name), format!("{v} is outside 1..={max}")));
            }
        }
        if self.heads % self.kv_heads != 0 {
            return Err(Error::config(
                f("kv_heads"),
                format!(
                    "{} does not divide heads = {} (grouped-query attention)",
                    self.kv_heads, self.heads
                ),
            ));
        }
        if self.head_dim % 2 != 0 {
            return Err(Error::config(
                f("head_dim"),
                format!("must be even for rotate-half RoPE, got {}", self.head_dim),
            ));
        }
        for (name, v) in [("eps", self.eps), ("rope_theta", self.rope_theta)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::config(
                    f(name),
                    format!("must be finite and > 0, got {v}"),
                ));
            }
        }
        if self.end_tokens.contains(&self.start_token) {
            return Err(Error::config(
                f("end_tokens"),
                format!("holds the start token {}", self.start_token),
            ));
        }
        Ok(())
    }
}

/// The whole model configuration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Config {
    pub layers: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub eps: f64,
    pub rope_theta: f64,
    pub video: VideoConfig,
    pub action: ActionConfig,
    pub vl: VlConfig,
    #[serde(skip_serializing_if = "AttentionMask::is_asymmetric")]
    pub attention_mask: AttentionMask,
    /// The subtask decoder (SPEC section 12); `None` without one (absent,
    /// or `layers: 0`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub subtask: Option<SubtaskConfig>,
}

/// Preset names accepted by [`Config::preset`].
pub const PRESETS: &[&str] = &["tiny", "small", "paper"];

/// One JSON object being read field by field, so that every error names the
/// field's dotted path.
struct Fields<'a> {
    path: &'a str,
    map: &'a Map<String, Value>,
    used: Vec<&'static str>,
}

impl<'a> Fields<'a> {
    fn new(path: &'a str, v: &'a Value) -> Result<Self> {
        match v.as_object() {
            Some(map) => Ok(Fields {
                path,
                map,
                used: Vec::new(),
            }),
            None => Err(Error::config(
                if path.is_empty() { "(root)" } else { path },
                format!("expected a JSON object, got {v}"),
            )),
        }
    }

    fn field_path(&self, name: &str) -> String {
        if self.path.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.path)
        }
    }

    fn value(&mut self, name: &'static str) -> Result<&'a Value> {
        self.used.push(name);
        self.map
            .get(name)
            .ok_or_else(|| Error::config(self.field_path(name), "missing"))
    }

    fn get<T: DeserializeOwned>(&mut self, name: &'static str) -> Result<T> {
        let v = self.value(name)?;
        serde_json::from_value(v.clone())
            .map_err(|e| Error::config(self.field_path(name), format!("{e} (got {v})")))
    }

    /// An optional field: `None` when absent.
    fn opt<T: DeserializeOwned>(&mut self, name: &'static str) -> Result<Option<T>> {
        if self.map.contains_key(name) {
            self.get(name).map(Some)
        } else {
            self.used.push(name);
            Ok(None)
        }
    }

    /// Reject fields nobody asked for.
    fn finish(self) -> Result<()> {
        for k in self.map.keys() {
            if !self.used.contains(&k.as_str()) {
                return Err(Error::config(self.field_path(k), "unknown field"));
            }
        }
        Ok(())
    }
}

impl Config {
    /// Parse the `ewam.config` JSON (no validation; see [`Config::validate`]).
    pub fn from_json(text: &str) -> Result<Config> {
        let root: Value = serde_json::from_str(text)
            .map_err(|e| Error::config("(root)", format!("not valid JSON: {e}")))?;
        Self::from_value(&root)
    }

    /// Parse and validate.
    pub fn from_json_validated(text: &str) -> Result<Config> {
        let c = Self::from_json(text)?;
        c.validate()?;
        Ok(c)
    }

    fn from_value(root: &Value) -> Result<Config> {
        let mut r = Fields::new("", root)?;
        let layers = r.get("layers")?;
        let heads = r.get("heads")?;
        let head_dim = r.get("head_dim")?;
        let eps = r.get("eps")?;
        let rope_theta = r.get("rope_theta")?;

        let mut v = Fields::new("video", r.value("video")?)?;
        let video = VideoConfig {
            dim: v.get("dim")?,
            ffn_dim: v.get("ffn_dim")?,
            latent_channels: v.get("latent_channels")?,
            patch: v.get("patch")?,
            cond_frames: v.get("cond_frames")?,
            future_frames: v.get("future_frames")?,
            latent_height: v.get("latent_height")?,
            latent_width: v.get("latent_width")?,
            freq_dim: v.get("freq_dim")?,
            shift: v.get("shift")?,
            condition_attention: v.get("condition_attention")?,
            cross_attn: v.get("cross_attn")?,
            text_dim: v.get("text_dim")?,
        };
        v.finish()?;

        let mut a = Fields::new("action", r.value("action")?)?;
        let action = ActionConfig {
            dim: a.get("dim")?,
            ffn_dim: a.get("ffn_dim")?,
            action_dim: a.get("action_dim")?,
            chunk: a.get("chunk")?,
            state_dim: a.get("state_dim")?,
            registers: a.get("registers")?,
            freq_dim: a.get("freq_dim")?,
            shift: a.get("shift")?,
            rope: a.get("rope")?,
            phase_head_dim: a.get("phase_head_dim")?,
        };
        a.finish()?;

        let mut l = Fields::new("vl", r.value("vl")?)?;
        let vl = VlConfig {
            dim: l.get("dim")?,
            source_layers: l.get("source_layers")?,
            layer_map: l.get("layer_map")?,
            rope: l.get("rope")?,
        };
        l.finish()?;
        let attention_mask = r.opt("attention_mask")?.unwrap_or_default();
        let subtask = match r.opt::<Value>("subtask")? {
            Some(v) => Self::subtask_from(&v)?,
            None => None,
        };
        r.finish()?;

        Ok(Config {
            layers,
            heads,
            head_dim,
            eps,
            rope_theta,
            video,
            action,
            vl,
            attention_mask,
            subtask,
        })
    }

    /// The `subtask` object; `layers: 0` means no decoder.
    fn subtask_from(v: &Value) -> Result<Option<SubtaskConfig>> {
        let mut t = Fields::new("subtask", v)?;
        let c = SubtaskConfig {
            layers: t.get("layers")?,
            heads: t.get("heads")?,
            kv_heads: t.get("kv_heads")?,
            head_dim: t.get("head_dim")?,
            ffn_dim: t.get("ffn_dim")?,
            eps: t.get("eps")?,
            rope_theta: t.get("rope_theta")?,
            max_tokens: t.get("max_tokens")?,
            start_token: t.get("start_token")?,
            end_tokens: t.get("end_tokens")?,
        };
        t.finish()?;
        Ok((c.layers > 0).then_some(c))
    }

    /// The JSON stored under `ewam.config` (field order as in the fixtures).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a Config always serialises")
    }

    /// A named preset: `tiny` (the fixtures' shape), `small` (CPU benchmarks,
    /// the paper's token counts at narrow widths), `paper` (SPEC section 2).
    pub fn preset(name: &str) -> Result<Config> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::arg(
                "preset",
                name,
                format!("unknown preset; expected one of {}", PRESETS.join(", ")),
            )),
        }
    }

    /// Exactly the configuration of the `tiny-isolated` fixture.
    pub fn tiny() -> Config {
        Config {
            layers: 3,
            heads: 2,
            head_dim: 32,
            eps: 1e-6,
            rope_theta: 10000.0,
            video: VideoConfig {
                dim: 64,
                ffn_dim: 128,
                latent_channels: 4,
                patch: [1, 2, 2],
                cond_frames: 1,
                future_frames: 2,
                latent_height: 4,
                latent_width: 6,
                freq_dim: 32,
                shift: 5.0,
                condition_attention: ConditionAttention::Isolated,
                cross_attn: false,
                text_dim: 24,
            },
            action: ActionConfig {
                dim: 48,
                ffn_dim: 96,
                action_dim: 16,
                chunk: 16,
                state_dim: 8,
                registers: 2,
                freq_dim: 32,
                shift: 1.0,
                rope: ActionRope::OneD,
                phase_head_dim: 16,
            },
            vl: VlConfig {
                dim: 40,
                source_layers: 2,
                layer_map: vec![0, 1, 1],
                rope: VlRope::None,
            },
            attention_mask: AttentionMask::Asymmetric,
            subtask: None,
        }
    }

    /// The paper's token counts (120 tokens per latent frame, 1 + 2 frames,
    /// 21 action tokens) at narrow widths, for CPU benchmarks.
    pub fn small() -> Config {
        Config {
            layers: 8,
            heads: 4,
            head_dim: 64,
            eps: 1e-6,
            rope_theta: 10000.0,
            video: VideoConfig {
                dim: 256,
                ffn_dim: 1024,
                latent_channels: 48,
                patch: [1, 2, 2],
                cond_frames: 1,
                future_frames: 2,
                latent_height: 20,
                latent_width: 24,
                freq_dim: 256,
                shift: 5.0,
                condition_attention: ConditionAttention::Isolated,
                cross_attn: false,
                text_dim: 256,
            },
            action: ActionConfig {
                dim: 256,
                ffn_dim: 1024,
                action_dim: 16,
                chunk: 16,
                state_dim: 16,
                registers: 4,
                freq_dim: 256,
                shift: 1.0,
                rope: ActionRope::OneD,
                phase_head_dim: 64,
            },
            vl: VlConfig {
                dim: 512,
                source_layers: 8,
                layer_map: (0..8).collect(),
                rope: VlRope::None,
            },
            attention_mask: AttentionMask::Asymmetric,
            subtask: None,
        }
    }

    /// SPEC section 2 (the action width is the spec's assumption).
    pub fn paper() -> Config {
        let mut layer_map: Vec<usize> = (0..28).collect();
        layer_map.extend([26, 27]);
        Config {
            layers: 30,
            heads: 24,
            head_dim: 128,
            eps: 1e-6,
            rope_theta: 10000.0,
            video: VideoConfig {
                dim: 3072,
                ffn_dim: 14336,
                latent_channels: 48,
                patch: [1, 2, 2],
                cond_frames: 1,
                future_frames: 2,
                latent_height: 20,
                latent_width: 24,
                freq_dim: 256,
                shift: 5.0,
                condition_attention: ConditionAttention::Isolated,
                cross_attn: false,
                text_dim: 4096,
            },
            action: ActionConfig {
                dim: 1024,
                ffn_dim: 4096,
                action_dim: 16,
                chunk: 16,
                state_dim: 16,
                registers: 4,
                freq_dim: 256,
                shift: 1.0,
                rope: ActionRope::OneD,
                phase_head_dim: 256,
            },
            vl: VlConfig {
                dim: 2048,
                source_layers: 28,
                layer_map,
                rope: VlRope::None,
            },
            attention_mask: AttentionMask::Asymmetric,
            subtask: None,
        }
    }

    /// Check every field; the error names the first offending one.
    pub fn validate(&self) -> Result<()> {
        fn positive(field: &str, v: usize) -> Result<()> {
            if v == 0 {
                return Err(Error::config(field, "must be > 0"));
            }
            Ok(())
        }
        fn even(field: &str, v: usize) -> Result<()> {
            positive(field, v)?;
            if v % 2 != 0 {
                return Err(Error::config(field, format!("must be even, got {v}")));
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
            if by != 0 && v % by != 0 {
                return Err(Error::config(
                    field,
                    format!("{v} is not divisible by {by_field} = {by}"),
                ));
            }
            Ok(())
        }

        super::bounds::check_fields(self)?;
        positive("layers", self.layers)?;
        positive("heads", self.heads)?;
        even("head_dim", self.head_dim)?;
        if self.head_dim < 6 {
            return Err(Error::config(
                "head_dim",
                format!(
                    "must be >= 6 for the video rope3d split (frame/row/column), got {}",
                    self.head_dim
                ),
            ));
        }
        finite_positive("eps", self.eps)?;
        finite_positive("rope_theta", self.rope_theta)?;

        let v = &self.video;
        positive("video.dim", v.dim)?;
        positive("video.ffn_dim", v.ffn_dim)?;
        positive("video.latent_channels", v.latent_channels)?;
        for (i, axis) in ["pt", "ph", "pw"].iter().enumerate() {
            if v.patch[i] == 0 {
                return Err(Error::config(
                    "video.patch",
                    format!("patch[{i}] ({axis}) must be > 0"),
                ));
            }
        }
        positive("video.cond_frames", v.cond_frames)?;
        positive("video.future_frames", v.future_frames)?;
        positive("video.latent_height", v.latent_height)?;
        positive("video.latent_width", v.latent_width)?;
        divisible(
            "video.cond_frames",
            v.cond_frames,
            "video.patch[0]",
            v.patch[0],
        )?;
        divisible(
            "video.future_frames",
            v.future_frames,
            "video.patch[0]",
            v.patch[0],
        )?;
        divisible(
            "video.latent_height",
            v.latent_height,
            "video.patch[1]",
            v.patch[1],
        )?;
        divisible(
            "video.latent_width",
            v.latent_width,
            "video.patch[2]",
            v.patch[2],
        )?;
        even("video.freq_dim", v.freq_dim)?;
        finite_positive("video.shift", v.shift)?;
        positive("video.text_dim", v.text_dim)?;

        let a = &self.action;
        positive("action.dim", a.dim)?;
        positive("action.ffn_dim", a.ffn_dim)?;
        positive("action.action_dim", a.action_dim)?;
        positive("action.chunk", a.chunk)?;
        positive("action.state_dim", a.state_dim)?;
        even("action.freq_dim", a.freq_dim)?;
        finite_positive("action.shift", a.shift)?;

        let l = &self.vl;
        positive("vl.dim", l.dim)?;
        positive("vl.source_layers", l.source_layers)?;
        if l.layer_map.len() != self.layers {
            return Err(Error::config(
                "vl.layer_map",
                format!(
                    "has {} entries, expected one per block (layers = {})",
                    l.layer_map.len(),
                    self.layers
                ),
            ));
        }
        for (i, &s) in l.layer_map.iter().enumerate() {
            if s >= l.source_layers {
                return Err(Error::config(
                    "vl.layer_map",
                    format!(
                        "entry {i} is {s}, outside the {} source layers",
                        l.source_layers
                    ),
                ));
            }
        }
        if let Some(t) = &self.subtask {
            t.validate()?;
        }
        super::bounds::check_products(self)
    }

    /// Whether every stream sees every stream (SPEC section 8).
    pub fn bidirectional(&self) -> bool {
        self.attention_mask == AttentionMask::Bidirectional
    }

    /// Whether the condition frame's rows run in every step's joint
    /// attention: `full` condition attention, or the bidirectional mask.
    pub fn condition_per_step(&self) -> bool {
        self.video.condition_attention == ConditionAttention::Full || self.bidirectional()
    }

    /// `heads * head_dim`: the width of the shared attention space.
    pub fn hd(&self) -> usize {
        self.heads * self.head_dim
    }

    /// Patch grid `(rows, cols)` of one latent frame.
    pub fn grid(&self) -> (usize, usize) {
        let v = &self.video;
        (v.latent_height / v.patch[1], v.latent_width / v.patch[2])
    }

    /// Tokens per latent token-frame: `(latent_height/ph) * (latent_width/pw)`.
    pub fn tokens_per_frame(&self) -> usize {
        let (r, c) = self.grid();
        r * c
    }

    /// Token frames of the condition (`cond_frames / pt`).
    pub fn cond_token_frames(&self) -> usize {
        self.video.cond_frames / self.video.patch[0]
    }

    /// Token frames of the future (`future_frames / pt`).
    pub fn future_token_frames(&self) -> usize {
        self.video.future_frames / self.video.patch[0]
    }

    /// Video condition tokens.
    pub fn cond_tokens(&self) -> usize {
        self.cond_token_frames() * self.tokens_per_frame()
    }

    /// Video future tokens.
    pub fn future_tokens(&self) -> usize {
        self.future_token_frames() * self.tokens_per_frame()
    }

    /// All video tokens (condition then future).
    pub fn video_tokens(&self) -> usize {
        self.cond_tokens() + self.future_tokens()
    }

    /// Action-stream tokens: 1 state + `chunk` + `registers`.
    pub fn action_tokens(&self) -> usize {
        1 + self.action.chunk + self.action.registers
    }

    /// Features of one patch: `C * pt * ph * pw` (patch embedding fan-in and
    /// video head output width).
    pub fn patch_features(&self) -> usize {
        let v = &self.video;
        v.latent_channels * v.patch[0] * v.patch[1] * v.patch[2]
    }

    /// Elements of one sample's future latent `[C, future_frames, H, W]`.
    pub fn future_latent_len(&self) -> usize {
        let v = &self.video;
        v.latent_channels * v.future_frames * v.latent_height * v.latent_width
    }

    /// Elements of one sample's condition latent `[C, cond_frames, H, W]`.
    pub fn cond_latent_len(&self) -> usize {
        let v = &self.video;
        v.latent_channels * v.cond_frames * v.latent_height * v.latent_width
    }

    /// Elements of one sample's action chunk `[chunk, action_dim]`.
    pub fn chunk_len(&self) -> usize {
        self.action.chunk * self.action.action_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY_FIXTURE: &str = r#"{"layers": 3, "heads": 2, "head_dim": 32, "eps": 1e-06, "rope_theta": 10000.0, "video": {"dim": 64, "ffn_dim": 128, "latent_channels": 4, "patch": [1, 2, 2], "cond_frames": 1, "future_frames": 2, "latent_height": 4, "latent_width": 6, "freq_dim": 32, "shift": 5.0, "condition_attention": "isolated", "cross_attn": false, "text_dim": 24}, "action": {"dim": 48, "ffn_dim": 96, "action_dim": 16, "chunk": 16, "state_dim": 8, "registers": 2, "freq_dim": 32, "shift": 1.0, "rope": "1d", "phase_head_dim": 16}, "vl": {"dim": 40, "source_layers": 2, "layer_map": [0, 1, 1], "rope": "none"}}"#;

    fn field_of(e: Error) -> String {
        match e {
            Error::Config { field, .. } => field,
            other => panic!("expected a config error, got {other}"),
        }
    }

    fn json_with(path: &[&str], value: Value) -> String {
        let mut root: Value = serde_json::from_str(TINY_FIXTURE).unwrap();
        let mut v = &mut root;
        for p in &path[..path.len() - 1] {
            v = v.get_mut(*p).unwrap();
        }
        v.as_object_mut()
            .unwrap()
            .insert(path[path.len() - 1].into(), value);
        root.to_string()
    }

    #[test]
    fn tiny_preset_is_the_fixture_config() {
        let c = Config::from_json_validated(TINY_FIXTURE).unwrap();
        assert_eq!(c, Config::tiny());
        // and it round-trips through JSON
        assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn presets_validate_and_have_the_documented_token_counts() {
        for name in PRESETS {
            Config::preset(name).unwrap().validate().unwrap();
        }
        let s = Config::small();
        assert_eq!(s.tokens_per_frame(), 120);
        assert_eq!((s.cond_tokens(), s.future_tokens()), (120, 240));
        assert_eq!(s.action_tokens(), 21);
        let p = Config::paper();
        assert_eq!(p.vl.layer_map.len(), 30);
        assert_eq!(&p.vl.layer_map[26..], &[26, 27, 26, 27]);
        assert_eq!(p.patch_features(), 192);
        assert_eq!(p.hd(), 3072);
        assert!(Config::preset("huge").is_err());
    }

    #[test]
    fn parse_errors_name_the_field() {
        let bad_type = json_with(&["video", "dim"], Value::String("wide".into()));
        assert_eq!(
            field_of(Config::from_json(&bad_type).unwrap_err()),
            "video.dim"
        );

        let mut root: Value = serde_json::from_str(TINY_FIXTURE).unwrap();
        root["action"].as_object_mut().unwrap().remove("chunk");
        assert_eq!(
            field_of(Config::from_json(&root.to_string()).unwrap_err()),
            "action.chunk"
        );

        let unknown = json_with(&["vl", "ropes"], Value::String("none".into()));
        assert_eq!(
            field_of(Config::from_json(&unknown).unwrap_err()),
            "vl.ropes"
        );

        let bad_enum = json_with(&["video", "condition_attention"], "causal".into());
        assert_eq!(
            field_of(Config::from_json(&bad_enum).unwrap_err()),
            "video.condition_attention"
        );
        let bad_rope = json_with(&["action", "rope"], "2d".into());
        assert_eq!(
            field_of(Config::from_json(&bad_rope).unwrap_err()),
            "action.rope"
        );
        assert_eq!(field_of(Config::from_json("[1, 2]").unwrap_err()), "(root)");
        let bad_mask = json_with(&["attention_mask"], "causal".into());
        assert_eq!(
            field_of(Config::from_json(&bad_mask).unwrap_err()),
            "attention_mask"
        );
    }

    /// SPEC section 12's decoder config: parsed (the shared fixture's
    /// JSON), round-tripped, `layers: 0` meaning none, and every bad value
    /// named by its field.
    #[test]
    fn subtask_config_parses_and_names_bad_fields() {
        let sub = serde_json::json!({"layers": 2, "heads": 4, "kv_heads": 2, "head_dim": 16,
            "ffn_dim": 64, "eps": 1e-6, "rope_theta": 1000000.0, "max_tokens": 12,
            "start_token": 1, "end_tokens": [2, 32]});
        let c = Config::from_json_validated(&json_with(&["subtask"], sub.clone())).unwrap();
        let t = c.subtask.clone().unwrap();
        assert_eq!(
            (t.heads, t.kv_heads, t.max_tokens, t.end_tokens.clone()),
            (4, 2, 12, vec![2, 32])
        );
        assert!(
            c.to_json()
                .ends_with(r#""start_token":1,"end_tokens":[2,32]}}"#),
            "{}",
            c.to_json()
        );
        assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
        let mut none = sub.clone();
        none["layers"] = 0.into();
        assert_eq!(
            Config::from_json_validated(&json_with(&["subtask"], none))
                .unwrap()
                .subtask,
            None
        );
        SubtaskConfig::paper().validate().unwrap();
        for (field, key, value) in [
            ("subtask.kv_heads", "kv_heads", serde_json::json!(3)),
            ("subtask.max_tokens", "max_tokens", serde_json::json!(0)),
            (
                "subtask.max_tokens",
                "max_tokens",
                serde_json::json!(MAX_SUBTASK_TOKENS + 1),
            ),
            ("subtask.head_dim", "head_dim", serde_json::json!(15)),
            ("subtask.eps", "eps", serde_json::json!(0.0)),
            ("subtask.end_tokens", "end_tokens", serde_json::json!([1])),
            ("subtask.start_token", "start_token", serde_json::json!(-1)),
        ] {
            let mut bad = sub.clone();
            bad[key] = value;
            let e = Config::from_json_validated(&json_with(&["subtask"], bad)).unwrap_err();
            assert_eq!(field_of(e), field, "{key}");
        }
        let mut extra = sub;
        extra["kv_head"] = 2.into();
        let e = Config::from_json(&json_with(&["subtask"], extra)).unwrap_err();
        assert_eq!(field_of(e), "subtask.kv_head");
    }

    /// `attention_mask` is optional (absent: asymmetric), round-trips, and
    /// is written only for the bidirectional mask, so asymmetric files keep
    /// their bytes.
    #[test]
    fn attention_mask_is_optional_and_round_trips() {
        let c = Config::from_json(TINY_FIXTURE).unwrap();
        assert_eq!(c.attention_mask, AttentionMask::Asymmetric);
        assert!(!c.to_json().contains("attention_mask"));
        let bi = json_with(&["attention_mask"], "bidirectional".into());
        let c = Config::from_json_validated(&bi).unwrap();
        assert!(c.bidirectional() && c.condition_per_step());
        assert!(c
            .to_json()
            .ends_with(r#","attention_mask":"bidirectional"}"#));
        assert_eq!(Config::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn validation_errors_name_the_field() {
        type Edit = Box<dyn Fn(&mut Config)>;
        let cases: Vec<(&str, Edit)> = vec![
            (
                "video.latent_height",
                Box::new(|c| c.video.latent_height = 5),
            ),
            ("video.latent_width", Box::new(|c| c.video.latent_width = 7)),
            ("video.cond_frames", Box::new(|c| c.video.patch[0] = 2)),
            (
                "video.future_frames",
                Box::new(|c| {
                    c.video.patch[0] = 2;
                    c.video.cond_frames = 2;
                    c.video.future_frames = 3;
                }),
            ),
            ("video.patch", Box::new(|c| c.video.patch[1] = 0)),
            ("vl.layer_map", Box::new(|c| c.vl.layer_map = vec![0, 1])),
            ("vl.layer_map", Box::new(|c| c.vl.layer_map = vec![0, 1, 2])),
            ("head_dim", Box::new(|c| c.head_dim = 31)),
            ("head_dim", Box::new(|c| c.head_dim = 4)),
            ("heads", Box::new(|c| c.heads = 0)),
            ("action.chunk", Box::new(|c| c.action.chunk = 0)),
            ("video.shift", Box::new(|c| c.video.shift = 0.0)),
            ("action.shift", Box::new(|c| c.action.shift = f64::NAN)),
            ("eps", Box::new(|c| c.eps = -1.0)),
            ("video.freq_dim", Box::new(|c| c.video.freq_dim = 31)),
            ("vl.dim", Box::new(|c| c.vl.dim = 0)),
        ];
        for (want, edit) in cases {
            let mut c = Config::tiny();
            edit(&mut c);
            let e = c.validate().unwrap_err();
            let msg = e.to_string();
            assert_eq!(field_of(e), want, "{msg}");
        }
    }
}
