//! The Qwen3-VL prompt (SPEC section 11): a checkpoint's `tokenizer.json`
//! (byte-level BPE through the `tokenizers` crate, fancy-regex backend) and
//! the chat template the VL stream is computed on.
//!
//! The token ids are the tokenizer's encoding, without added special tokens
//! (`add_special_tokens = false`), of
//!
//! ```text
//! <|im_start|>user\n
//!   ( <|vision_start|> <|image_pad|> x tokens_i <|vision_end|> )  for each image i
//! INSTRUCTION<|im_end|>\n<|im_start|>assistant\n
//! ```
//!
//! The special tokens are the tokenizer's added tokens, looked up by their
//! strings. Added tokens split the text before normalisation and
//! pre-tokenisation, so the ids are built piecewise: the special ids, and the
//! encodings of the text between them (`user\n`, the instruction, `\n`,
//! `assistant\n`), which is exactly the encoding of the whole string. An
//! instruction that itself contains a special token's text is refused (the
//! whole-string encoding would turn it into that token and shift the image
//! positions).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The tokenizer the random Qwen3-VL presets embed (`assets/qwen3vl-tokenizer.json`,
/// written by `tools/qwen3vl_fixtures.py`): byte-level BPE in Qwen's shape,
/// 415 tokens and the special tokens 415..=421.
pub const EMBEDDED_TOKENIZER: &[u8] = include_bytes!("../../../assets/qwen3vl-tokenizer.json");

/// The name errors give [`EMBEDDED_TOKENIZER`].
const EMBEDDED_NAME: &str = "<embedded assets/qwen3vl-tokenizer.json>";

/// The special tokens of the template, by string.
pub const IM_START: &str = "<|im_start|>";
pub const IM_END: &str = "<|im_end|>";
pub const VISION_START: &str = "<|vision_start|>";
pub const VISION_END: &str = "<|vision_end|>";
pub const IMAGE_PAD: &str = "<|image_pad|>";

/// Ids of the template's special tokens in one tokenizer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SpecialTokens {
    pub im_start: u32,
    pub im_end: u32,
    pub vision_start: u32,
    pub vision_end: u32,
    /// `<|image_pad|>`: the checkpoint's `image_token_id`.
    pub image_pad: u32,
}

/// One prompt's token ids and where its image tokens are.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prompt {
    /// The template's token ids.
    pub ids: Vec<u32>,
    /// `true` at the `<|image_pad|>` positions (`vl.image_mask`).
    pub image_mask: Vec<bool>,
    /// Per image, `(start, len)`: the `<|image_pad|>` run in `ids`.
    pub image_spans: Vec<(usize, usize)>,
}

/// A `tokenizer.json` and the template's special tokens.
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    /// The file (or the name given to bytes) errors name.
    source: PathBuf,
    specials: SpecialTokens,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("source", &self.source)
            .field("specials", &self.specials)
            .finish_non_exhaustive()
    }
}

impl Tokenizer {
    /// The text of generated `ids`, special tokens skipped (SPEC section 12).
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.inner.decode(ids, true).map_err(|e| Error::File {
            path: self.source.clone(),
            message: format!("cannot decode ids {ids:?}: {e}"),
        })
    }

    /// Load `path` (a Hugging Face `tokenizer.json`).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        Self::from_bytes(&crate::files::read(path)?, path)
    }

    /// Parse a `tokenizer.json` held in memory; `name` is what errors call it.
    pub fn from_bytes(bytes: &[u8], name: impl AsRef<Path>) -> Result<Self> {
        let source = name.as_ref().to_path_buf();
        let inner = tokenizers::Tokenizer::from_bytes(bytes).map_err(|e| Error::File {
            path: source.clone(),
            message: format!("not a readable tokenizer.json: {e}"),
        })?;
        let id = |token: &str| {
            inner.token_to_id(token).ok_or_else(|| Error::File {
                path: source.clone(),
                message: format!("the tokenizer has no token {token}"),
            })
        };
        let specials = SpecialTokens {
            im_start: id(IM_START)?,
            im_end: id(IM_END)?,
            vision_start: id(VISION_START)?,
            vision_end: id(VISION_END)?,
            image_pad: id(IMAGE_PAD)?,
        };
        // Only special added tokens keep an instruction from spelling them:
        // a plain one would let `<|im_end|>` through as text.
        let added = inner.get_added_tokens_decoder();
        for token in [IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD] {
            let id = id(token)?;
            if !added.get(&id).is_some_and(|t| t.special) {
                return Err(Error::File {
                    path: source.clone(),
                    message: format!(
                        "{token} (id {id}) is not a special added token (`\"special\": true` \
                         in `added_tokens`): instructions could spell it as text"
                    ),
                });
            }
        }
        Ok(Tokenizer {
            inner,
            source,
            specials,
        })
    }

    /// [`EMBEDDED_TOKENIZER`], the random presets' tokenizer.
    pub fn embedded() -> Result<Self> {
        Self::from_bytes(EMBEDDED_TOKENIZER, EMBEDDED_NAME)
    }

    /// The template's special token ids.
    pub fn specials(&self) -> SpecialTokens {
        self.specials
    }

    /// The file (or name) this tokenizer was loaded from.
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Vocabulary size including the added tokens.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The encoding of `text` without added special tokens
    /// (`add_special_tokens = false`); added tokens in `text` are recognised.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self.inner.encode(text, false).map_err(|e| Error::File {
            path: self.source.clone(),
            message: format!("encoding {text:?}: {e}"),
        })?;
        Ok(enc.get_ids().to_vec())
    }

    /// The prompt for `instruction` and images of `image_tokens[i]` merged
    /// tokens each ([`super::image::merged_tokens`]), in SPEC 11's template.
    pub fn prompt(&self, instruction: &str, image_tokens: &[usize]) -> Result<Prompt> {
        let s = self.specials;
        if let Some(i) = image_tokens.iter().position(|&n| n == 0) {
            return Err(Error::arg(
                "qwen3vl prompt",
                "image_tokens",
                format!("image {i} has no tokens"),
            ));
        }
        let text = self.encode(instruction)?;
        if let Some(special) = self.special_in(&text) {
            return Err(Error::arg(
                "qwen3vl prompt",
                "instruction",
                format!("contains the special token {special}"),
            ));
        }
        let mut ids = vec![s.im_start];
        ids.extend(self.encode("user\n")?);
        let mut image_spans = Vec::with_capacity(image_tokens.len());
        for &n in image_tokens {
            ids.push(s.vision_start);
            image_spans.push((ids.len(), n));
            ids.extend(std::iter::repeat_n(s.image_pad, n));
            ids.push(s.vision_end);
        }
        ids.extend(text);
        ids.push(s.im_end);
        ids.extend(self.encode("\n")?);
        ids.push(s.im_start);
        ids.extend(self.encode("assistant\n")?);
        let image_mask = ids.iter().map(|&t| t == s.image_pad).collect();
        Ok(Prompt {
            ids,
            image_mask,
            image_spans,
        })
    }

    /// The first added special token among `ids`, by content.
    fn special_in(&self, ids: &[u32]) -> Option<String> {
        let added = self.inner.get_added_tokens_decoder();
        ids.iter().find_map(|id| {
            added
                .get(id)
                .filter(|t| t.special)
                .map(|t| t.content.clone())
        })
    }
}

/// The whole template as one string (what transformers' processor encodes);
/// [`Tokenizer::prompt`] builds the same ids piecewise.
pub fn template(instruction: &str, image_tokens: &[usize]) -> String {
    let mut s = format!("{IM_START}user\n");
    for &n in image_tokens {
        s.push_str(VISION_START);
        s.push_str(&IMAGE_PAD.repeat(n));
        s.push_str(VISION_END);
    }
    s.push_str(instruction);
    s.push_str(IM_END);
    s.push('\n');
    s.push_str(IM_START);
    s.push_str("assistant\n");
    s
}
