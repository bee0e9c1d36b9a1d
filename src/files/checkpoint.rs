//! The one strict, sharded safetensors checkpoint reader every model loads
//! through: the policy's weights file (one file, its config in the header's
//! metadata), Qwen3-VL's Hugging Face directory and the Wan2.2 VAE's
//! diffusers directory (each one file, or shards listed by an index's
//! `weight_map`).
//!
//! Opening ([`Shards::file`], [`Shards::dir`]) reads only the headers;
//! [`Shards::check`] then checks every tensor against the model's
//! [`Schema`] ([`super::strict`]): each expected tensor stored once, in one
//! shard, with its shape and a weight dtype; nothing unexpected; the index
//! agreeing with the shards; every problem named in one error. Tensors are
//! then read one at a time ([`Checkpoint::read_bytes`]: seek + read of that
//! range only), so a multi-gigabyte checkpoint never sits in host memory
//! whole.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ewam_kernels::Dtype;
use serde_json::Value;

use super::stfile::{self, Entry, Header};
use super::strict::{check_entry, check_extras, problems_error, st_dtype, Problems};
use crate::tensor::decode;
use crate::{Error, Result};

/// What a checkpoint must hold.
#[derive(Debug, Clone, Copy)]
pub struct Schema<'a> {
    /// Every tensor `(name, shape)`, in the order [`Checkpoint::tensors`]
    /// keeps.
    pub tensors: &'a [(String, Vec<usize>)],
    /// Stored names that are neither expected nor a problem (e.g. a tied
    /// `lm_head.weight`).
    pub ignored: &'a [&'a str],
    /// Names the schema in errors ("the config's schema").
    pub name: &'a str,
}

/// One checked tensor of a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    /// Index into [`Checkpoint::shards`].
    pub shard: usize,
    /// Absolute byte range in the shard.
    pub start: u64,
    pub end: u64,
}

impl TensorInfo {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Bytes of storage (`numel * dtype.size()`).
    pub fn bytes(&self) -> u64 {
        self.end - self.start
    }
}

/// A host tensor of a CPU reference: shape and f32 values (C order).
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

fn file_err(path: &Path, message: impl Into<String>) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// A checkpoint's files opened and their headers read, not yet checked.
#[derive(Debug)]
pub struct Shards {
    /// Names the checkpoint in errors: the file, or the directory.
    label: PathBuf,
    files: Vec<(PathBuf, File)>,
    headers: Vec<Header>,
    /// The index's `weight_map` (tensor -> shard file), when sharded.
    weight_map: Option<BTreeMap<String, String>>,
}

impl Shards {
    /// One safetensors file.
    pub fn file(path: &Path) -> Result<Shards> {
        let (file, header) = stfile::read_header(path)?;
        Ok(Shards {
            label: path.to_path_buf(),
            files: vec![(path.to_path_buf(), file)],
            headers: vec![header],
            weight_map: None,
        })
    }

    /// A directory's `single` file, else the shards its `index` lists (plain
    /// file names inside `dir`); `what` names the kind of directory in the
    /// error when it has neither. Errors name `single`'s path for a single
    /// file, else the directory.
    pub fn dir(dir: &Path, single: &str, index: &str, what: &str) -> Result<Shards> {
        let single_path = dir.join(single);
        if single_path.is_file() {
            return Shards::file(&single_path);
        }
        let index_path = dir.join(index);
        if !index_path.is_file() {
            return Err(file_err(dir, format!("no {single} or {index}: not {what}")));
        }
        let (names, map) = read_index(&index_path)?;
        let mut files = Vec::with_capacity(names.len());
        let mut headers = Vec::with_capacity(names.len());
        for name in &names {
            let path = dir.join(name);
            let (file, header) = stfile::read_header(&path)?;
            files.push((path, file));
            headers.push(header);
        }
        Ok(Shards {
            label: dir.to_path_buf(),
            files,
            headers,
            weight_map: Some(map),
        })
    }

    /// Name the checkpoint `label` in errors instead.
    pub fn named(mut self, label: &Path) -> Shards {
        self.label = label.to_path_buf();
        self
    }

    /// The parsed headers, one per shard.
    pub fn headers(&self) -> &[Header] {
        &self.headers
    }

    /// What names the checkpoint in errors.
    pub fn label(&self) -> &Path {
        &self.label
    }

    /// Check every tensor against `schema` ([`check_headers`]).
    pub fn check(self, schema: &Schema<'_>) -> Result<Checkpoint> {
        let tensors = check_headers(&self.label, &self.headers, self.weight_map.as_ref(), schema)?;
        let index = tensors
            .iter()
            .enumerate()
            .map(|(i, t)| (t.name.clone(), i))
            .collect();
        Ok(Checkpoint {
            label: self.label,
            shards: self
                .files
                .into_iter()
                .map(|(p, f)| (p, Mutex::new(f)))
                .collect(),
            tensors,
            index,
        })
    }
}

/// The shard file names of an index file (`weight_map`: tensor -> file),
/// each a plain file name inside the directory; returns (files in first-use
/// order, tensor -> file).
fn read_index(path: &Path) -> Result<(Vec<String>, BTreeMap<String, String>)> {
    let text = crate::files::read_to_string(path)?;
    let root: Value = serde_json::from_str(&text)
        .map_err(|e| file_err(path, format!("not a JSON shard index: {e}")))?;
    let map = root
        .get("weight_map")
        .and_then(Value::as_object)
        .ok_or_else(|| file_err(path, "no `weight_map` object"))?;
    let mut files: Vec<String> = Vec::new();
    let mut weight_map = BTreeMap::new();
    for (name, file) in map {
        let file = file.as_str().ok_or_else(|| {
            file_err(path, format!("weight_map `{name}`: not a file name string"))
        })?;
        let plain = !file.is_empty()
            && file != "."
            && file != ".."
            && !file.contains(['/', '\\'])
            && !file.contains('\0');
        if !plain {
            return Err(file_err(
                path,
                format!("weight_map `{name}`: {file:?} is not a file name inside the directory"),
            ));
        }
        if !files.iter().any(|f| f == file) {
            files.push(file.to_string());
        }
        weight_map.insert(name.clone(), file.to_string());
    }
    Ok((files, weight_map))
}

/// The tensors of all shards by name (`(shard, entry)`), with the problems of
/// the sharding itself: a tensor in two shards, a `weight_map` entry naming a
/// shard that lacks the tensor.
fn merge_shards<'h>(
    headers: &'h [Header],
    weight_map: Option<&BTreeMap<String, String>>,
    problems: &mut Problems,
) -> BTreeMap<&'h str, (usize, &'h Entry)> {
    let mut all: BTreeMap<&str, (usize, &Entry)> = BTreeMap::new();
    for (s, h) in headers.iter().enumerate() {
        for (name, e) in &h.entries {
            if let Some((first, _)) = all.get(name.as_str()) {
                problems.push((
                    name.clone(),
                    format!(
                        "stored twice, in {} and {}",
                        headers[*first].path.display(),
                        h.path.display()
                    ),
                ));
            } else {
                all.insert(name, (s, e));
            }
        }
    }
    for (name, file) in weight_map.into_iter().flatten() {
        let holder = all.get(name.as_str()).map(|(s, _)| &headers[*s].path);
        if holder.and_then(|p| p.file_name()) != Some(std::ffi::OsStr::new(file)) {
            problems.push((
                name.clone(),
                format!("the shard index maps it to {file}, which does not hold it"),
            ));
        }
    }
    all
}

/// The checks of [`Shards::check`] on parsed headers (`label` names the
/// checkpoint in errors): every `schema` tensor present once, of its shape
/// and a weight dtype; nothing else but `schema.ignored`; the shard index
/// (when given) agreeing with the shards. No file access (the fuzz targets
/// drive it from bytes).
pub fn check_headers(
    label: &Path,
    headers: &[Header],
    weight_map: Option<&BTreeMap<String, String>>,
    schema: &Schema<'_>,
) -> Result<Vec<TensorInfo>> {
    let mut problems = Problems::new();
    let all = merge_shards(headers, weight_map, &mut problems);
    let mut tensors = Vec::with_capacity(schema.tensors.len());
    for (name, shape) in schema.tensors {
        let stored = all.get(name.as_str()).copied();
        let dtype = check_entry(name, shape, stored.map(|(_, e)| e), &mut problems);
        if let (Some(dtype), Some((shard, e))) = (dtype, stored) {
            tensors.push(TensorInfo {
                name: name.clone(),
                shape: shape.clone(),
                dtype,
                shard,
                start: e.start,
                end: e.end,
            });
        }
    }
    let names = schema.tensors.iter().map(|(n, _)| n.as_str());
    check_extras(names, all.keys().copied(), schema.ignored, &mut problems);
    problems_error(label, schema.name, problems)?;
    Ok(tensors)
}

/// An open, checked checkpoint. Tensors are read on demand.
#[derive(Debug)]
pub struct Checkpoint {
    label: PathBuf,
    shards: Vec<(PathBuf, Mutex<File>)>,
    /// In schema order.
    tensors: Vec<TensorInfo>,
    index: HashMap<String, usize>,
}

impl Checkpoint {
    /// What names the checkpoint in errors: the file, or the directory.
    pub fn label(&self) -> &Path {
        &self.label
    }

    /// The shard files, in the order [`TensorInfo::shard`] indexes.
    pub fn shards(&self) -> Vec<&Path> {
        self.shards.iter().map(|(p, _)| p.as_path()).collect()
    }

    /// Every checked tensor, in schema order.
    pub fn tensors(&self) -> &[TensorInfo] {
        &self.tensors
    }

    /// Total bytes of tensor data.
    pub fn data_bytes(&self) -> u64 {
        self.tensors.iter().map(TensorInfo::bytes).sum()
    }

    /// One tensor's record; an unknown name is an error naming it.
    pub fn info(&self, name: &str) -> Result<&TensorInfo> {
        self.index
            .get(name)
            .map(|&i| &self.tensors[i])
            .ok_or_else(|| Error::Tensor {
                file: self.label.display().to_string(),
                name: name.into(),
                message: "no such tensor in this model".into(),
            })
    }

    /// The raw stored bytes of one tensor (seek + read of that range only).
    pub fn read_bytes(&self, name: &str) -> Result<Vec<u8>> {
        let t = self.info(name)?;
        let (path, file) = &self.shards[t.shard];
        let entry = Entry {
            name: t.name.clone(),
            dtype: st_dtype(t.dtype).into(),
            shape: t.shape.clone(),
            start: t.start,
            end: t.end,
        };
        let mut f = file
            .lock()
            .map_err(|_| Error::Internal("checkpoint file lock poisoned".into()))?;
        stfile::read_entry(&mut f, path, &entry)
    }

    /// One tensor dequantised to f32 (exact: bf16 and f16 widen exactly).
    pub fn read_f32(&self, name: &str) -> Result<Vec<f32>> {
        let t = self.info(name)?;
        Ok(decode(&self.read_bytes(name)?, t.dtype, t.numel()))
    }

    /// Check the recorded tensors against another `schema` (a config other
    /// than the checkpoint's own, e.g. a preset): each present with its
    /// shape, nothing else.
    pub fn check_schema(&self, schema: &Schema<'_>) -> Result<()> {
        let mut problems = Problems::new();
        for (name, shape) in schema.tensors {
            match self.index.get(name) {
                None => {
                    problems.push((name.clone(), format!("missing (expected shape {shape:?})")))
                }
                Some(&i) if &self.tensors[i].shape != shape => problems.push((
                    name.clone(),
                    format!("shape {:?}, expected {shape:?}", self.tensors[i].shape),
                )),
                Some(_) => {}
            }
        }
        let names = schema.tensors.iter().map(|(n, _)| n.as_str());
        let stored = self.tensors.iter().map(|t| t.name.as_str());
        check_extras(names, stored, &[], &mut problems);
        problems_error(&self.label, schema.name, problems)
    }

    /// A host `get` for a model's typed-weights builder: reads `name`,
    /// checking the asked shape against the recorded one.
    pub fn host_get(&self) -> impl FnMut(&str, &[usize]) -> Result<HostTensor> + '_ {
        move |name, shape| {
            let info = self.info(name)?;
            if info.shape != shape {
                return Err(Error::Tensor {
                    file: self.label.display().to_string(),
                    name: name.into(),
                    message: format!("shape {:?}, expected {shape:?}", info.shape),
                });
            }
            Ok(HostTensor {
                shape: shape.to_vec(),
                data: self.read_f32(name)?,
            })
        }
    }
}
