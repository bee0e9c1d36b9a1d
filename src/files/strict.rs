//! The strict schema check every checkpoint loader shares (the policy's
//! weights file, Qwen3-VL's checkpoint, the Wan2.2 VAE): each expected
//! tensor present with its shape and a weight dtype, nothing unexpected,
//! and every problem named in one error.

use std::collections::HashSet;
use std::path::Path;

use ewam_kernels::{Dtype, Error, Result};

use crate::files::stfile::Entry;

/// `(tensor, what is wrong)` problems found so far.
pub type Problems = Vec<(String, String)>;

/// The weight dtype of a safetensors dtype string (F32, F16, BF16).
pub fn weight_dtype(s: &str) -> Option<Dtype> {
    match s {
        "F32" => Some(Dtype::F32),
        "F16" => Some(Dtype::F16),
        "BF16" => Some(Dtype::BF16),
        _ => None,
    }
}

/// The safetensors dtype string of a dtype ([`weight_dtype`]'s inverse).
pub fn st_dtype(d: Dtype) -> &'static str {
    match d {
        Dtype::F32 => "F32",
        Dtype::F16 => "F16",
        Dtype::BF16 => "BF16",
        Dtype::U32 => "U32",
    }
}

/// Check the stored entry of `name` (`None`: not stored) against its
/// expected shape, adding what is wrong to `problems`; its dtype when it
/// passes.
pub fn check_entry(
    name: &str,
    shape: &[usize],
    entry: Option<&Entry>,
    problems: &mut Problems,
) -> Option<Dtype> {
    let Some(e) = entry else {
        problems.push((name.into(), format!("missing (expected shape {shape:?})")));
        return None;
    };
    let dtype = weight_dtype(&e.dtype);
    if dtype.is_none() {
        problems.push((
            name.into(),
            format!("dtype {} is not a weight dtype (F32, F16 or BF16)", e.dtype),
        ));
    }
    if e.shape != shape {
        problems.push((
            name.into(),
            format!("shape {:?}, expected {shape:?}", e.shape),
        ));
    }
    dtype.filter(|_| e.shape == shape)
}

/// A problem for every stored name that is neither expected nor `ignored`.
pub fn check_extras<'a>(
    expected: impl IntoIterator<Item = &'a str>,
    stored: impl IntoIterator<Item = &'a str>,
    ignored: &[&str],
    problems: &mut Problems,
) {
    let known: HashSet<&str> = expected.into_iter().collect();
    for name in stored {
        if !known.contains(name) && !ignored.contains(&name) {
            problems.push((
                name.to_string(),
                "extra: not a tensor of this config".into(),
            ));
        }
    }
}

/// One error for all `problems` of the file at `path`: a tensor error for
/// one, a file error listing them (`"{n} tensors do not match {schema}"`)
/// for several.
pub fn problems_error(path: &Path, schema: &str, mut problems: Problems) -> Result<()> {
    match problems.len() {
        0 => Ok(()),
        1 => {
            let (name, message) = problems.remove(0);
            Err(Error::Tensor {
                file: path.display().to_string(),
                name,
                message,
            })
        }
        n => {
            let list: Vec<String> = problems
                .iter()
                .map(|(t, m)| format!("  `{t}`: {m}"))
                .collect();
            Err(Error::File {
                path: path.to_path_buf(),
                message: format!("{n} tensors do not match {schema}:\n{}", list.join("\n")),
            })
        }
    }
}
