//! Random-weight Qwen3-VL checkpoint directories for demos, benchmarks and
//! tests (`ewam init-weights --vl-out DIR`): what `save_pretrained` writes
//! (`config.json`, `model.safetensors`, `tokenizer.json`,
//! `preprocessor_config.json`), loadable by transformers and by the engine.
//!
//! The tokenizer is the small byte-level BPE of `assets/` (Qwen's shape,
//! 415 tokens + the special tokens), so the presets' vocabularies are that
//! small; the `paper` preset keeps Qwen3-VL-2B's 151936 rows and token ids
//! for its cost, with the same small tokenizer (its ids all lie below).

use std::collections::BTreeMap;
use std::path::Path;

use ewam_kernels::{Dtype, Error, Result};

use super::config::Qwen3VlConfig;
use super::prompt::{Tokenizer, EMBEDDED_TOKENIZER};
use super::weights::schema;
use crate::files::stfile::write_atomic;
use crate::models::ewam::checkpoint::write_random;
use crate::models::ewam::schema::{Init, TensorSpec};

/// The files a checkpoint directory holds, in writing order.
pub const FILES: [&str; 4] = [
    "config.json",
    "preprocessor_config.json",
    "tokenizer.json",
    "model.safetensors",
];

/// How a tensor of the checkpoint is initialised, from its name.
fn init_of(name: &str, shape: &[usize]) -> Init {
    let last = name.rsplit('.').next().unwrap_or("");
    let norm = ["norm", "layernorm", "q_norm", "k_norm"]
        .iter()
        .any(|n| name.contains(n));
    match (last, shape.len()) {
        ("bias", _) => Init::Bias,
        ("weight", 1) if norm => Init::Norm,
        _ if name.ends_with("pos_embed.weight") || name.ends_with("embed_tokens.weight") => {
            Init::Registers
        }
        _ => Init::Matrix {
            fan_in: shape[1..].iter().product::<usize>().max(1),
        },
    }
}

/// `preprocessor_config.json` of a config: the Qwen2VL image processor at
/// Qwen3-VL-2B's settings (mean/std 0.5, the config's patching), with pixel
/// limits from one merged token to 16384 of them.
pub fn preprocessor_json(cfg: &Qwen3VlConfig) -> String {
    let v = &cfg.vision;
    let f = v.patch_size * v.spatial_merge_size;
    serde_json::json!({
        "image_processor_type": "Qwen2VLImageProcessor",
        "do_resize": true,
        "do_rescale": true,
        "rescale_factor": 1.0 / 255.0,
        "do_normalize": true,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
        "patch_size": v.patch_size,
        "temporal_patch_size": v.temporal_patch_size,
        "merge_size": v.spatial_merge_size,
        "size": {"shortest_edge": f * f, "longest_edge": 16384 * f * f},
    })
    .to_string()
}

/// Write a random checkpoint of `cfg` into `dir` (created if missing; the
/// caller has checked it may write [`FILES`] there). Returns tensor bytes.
pub fn write_checkpoint(
    cfg: &Qwen3VlConfig,
    seed: u64,
    dtype: Dtype,
    dir: &Path,
    progress: bool,
) -> Result<u64> {
    let tok = Tokenizer::from_bytes(EMBEDDED_TOKENIZER, "assets/qwen3vl-tokenizer.json")?;
    let sp = tok.specials();
    // The checkpoint's special ids are the tokenizer's (the `paper` preset's
    // 151652..151655 become the small tokenizer's 418..420).
    let mut cfg = cfg.clone();
    cfg.image_token_id = sp.image_pad;
    cfg.vision_start_token_id = sp.vision_start;
    cfg.vision_end_token_id = sp.vision_end;
    cfg.video_token_id = match tok.encode("<|video_pad|>")?.as_slice() {
        [id] => *id,
        _ => {
            return Err(Error::Internal(
                "the embedded tokenizer has no <|video_pad|> token".into(),
            ))
        }
    };
    cfg.validate()?;
    if tok.vocab_size() > cfg.text.vocab_size {
        return Err(Error::arg(
            "init-weights",
            "--vl-out",
            format!(
                "the tokenizer's {} tokens exceed the vocabulary of {}",
                tok.vocab_size(),
                cfg.text.vocab_size
            ),
        ));
    }
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    write_atomic(&dir.join("config.json"), cfg.to_json().as_bytes())?;
    write_atomic(
        &dir.join("preprocessor_config.json"),
        preprocessor_json(&cfg).as_bytes(),
    )?;
    write_atomic(&dir.join("tokenizer.json"), EMBEDDED_TOKENIZER)?;
    let specs: Vec<TensorSpec> = schema(&cfg)
        .into_iter()
        .map(|(name, shape)| TensorSpec {
            init: init_of(&name, &shape),
            name,
            shape,
        })
        .collect();
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    write_random(
        &specs,
        &meta,
        seed,
        dtype,
        &dir.join("model.safetensors"),
        progress,
    )
}
