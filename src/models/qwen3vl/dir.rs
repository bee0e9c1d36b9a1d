//! A Qwen3-VL checkpoint directory's three configuration files, read and
//! checked against each other before any weight is read: `config.json`
//! ([`Qwen3VlConfig`]), `preprocessor_config.json`
//! ([`ImageProcessorConfig`]) and `tokenizer.json` ([`Tokenizer`]). The
//! preprocessing must cut images the way the vision tower reads them
//! (`patch_size`, `temporal_patch_size`, `merge_size` against
//! `vision_config`'s), and the tokenizer's template tokens must be the ids
//! `config.json` names; a disagreement is an error naming both files.

use std::path::{Path, PathBuf};

use super::config::Qwen3VlConfig;
use super::image::ImageProcessorConfig;
use super::prompt::Tokenizer;
use crate::{Error, Result};

/// The checked configuration files of a checkpoint directory.
#[derive(Debug)]
pub struct VlDir {
    pub cfg: Qwen3VlConfig,
    pub image: ImageProcessorConfig,
    pub tokenizer: Tokenizer,
    /// The ids greedy generation stops before: `eos_token_id` of
    /// `generation_config.json`, else of `config.json` (an id or a list;
    /// none: generation runs to its token count).
    pub eos: Vec<u32>,
}

impl VlDir {
    /// Read and cross-check `dir`'s configuration files.
    pub fn open(dir: &Path) -> Result<VlDir> {
        let cfg = Qwen3VlConfig::load(&dir.join("config.json"))?;
        let image = ImageProcessorConfig::from_file(dir.join("preprocessor_config.json"))?;
        let tokenizer = Tokenizer::from_file(dir.join("tokenizer.json"))?;
        check_agree(dir, &cfg, &image, &tokenizer)?;
        let eos = eos_ids(dir, cfg.text.vocab_size)?;
        Ok(VlDir {
            cfg,
            image,
            tokenizer,
            eos,
        })
    }
}

/// `eos_token_id` of `dir`'s `generation_config.json` (when the file exists
/// and has the key), else of `config.json` (top level, then `text_config`):
/// an id or a list of ids, each inside the vocabulary.
pub fn eos_ids(dir: &Path, vocab: usize) -> Result<Vec<u32>> {
    for (file, paths) in [
        ("generation_config.json", &[&[][..]][..]),
        ("config.json", &[&[][..], &["text_config"][..]][..]),
    ] {
        let path = dir.join(file);
        if !path.exists() {
            continue;
        }
        let text = String::from_utf8_lossy(&crate::files::read(&path)?).into_owned();
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::File {
            path: path.clone(),
            message: format!("not JSON: {e}"),
        })?;
        for p in paths {
            let obj = p.iter().try_fold(&v, |o, k| o.get(*k));
            let Some(e) = obj.and_then(|o| o.get("eos_token_id")) else {
                continue;
            };
            let ids: Vec<&serde_json::Value> = match e {
                serde_json::Value::Array(a) => a.iter().collect(),
                serde_json::Value::Null => continue,
                one => vec![one],
            };
            return ids
                .into_iter()
                .map(|x| match x.as_u64() {
                    Some(id) if (id as usize) < vocab => Ok(id as u32),
                    _ => Err(Error::File {
                        path: path.clone(),
                        message: format!(
                            "`eos_token_id` {x} is not an id of the {vocab}-token vocabulary"
                        ),
                    }),
                })
                .collect();
        }
    }
    Ok(Vec::new())
}

/// The checks of [`VlDir::open`] on parsed files (`dir` names them).
pub fn check_agree(
    dir: &Path,
    cfg: &Qwen3VlConfig,
    image: &ImageProcessorConfig,
    tokenizer: &Tokenizer,
) -> Result<()> {
    let config = dir.join("config.json");
    let pre = dir.join("preprocessor_config.json");
    let v = &cfg.vision;
    for (field, ours, theirs, name) in [
        ("patch_size", image.patch_size, v.patch_size, "patch_size"),
        (
            "temporal_patch_size",
            image.temporal_patch_size,
            v.temporal_patch_size,
            "temporal_patch_size",
        ),
        (
            "merge_size",
            image.merge_size,
            v.spatial_merge_size,
            "spatial_merge_size",
        ),
    ] {
        if ours != theirs {
            return Err(disagree(
                &pre,
                format!(
                    "`{field}` {ours} disagrees with {}'s `vision_config.{name}` {theirs}: \
                     the images would be cut otherwise than the vision tower reads them",
                    config.display()
                ),
            ));
        }
    }
    let s = tokenizer.specials();
    for (field, id, token) in [
        ("image_token_id", cfg.image_token_id, s.image_pad),
        (
            "vision_start_token_id",
            cfg.vision_start_token_id,
            s.vision_start,
        ),
        ("vision_end_token_id", cfg.vision_end_token_id, s.vision_end),
    ] {
        if id != token {
            return Err(disagree(
                &config,
                format!(
                    "`{field}` {id} disagrees with {}, whose token for it is id {token}",
                    dir.join("tokenizer.json").display()
                ),
            ));
        }
    }
    Ok(())
}

fn disagree(path: &Path, message: String) -> Error {
    Error::File {
        path: PathBuf::from(path),
        message,
    }
}
