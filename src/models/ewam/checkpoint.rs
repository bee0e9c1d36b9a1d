//! Weights files: a streaming reader, the host weights of the CPU reference,
//! and the deterministic random-weights writer of `ewam init-weights`.
//!
//! [`WeightFile::open`] reads only the 8-byte length and the JSON header,
//! parses and validates `ewam.config` from `__metadata__`, and checks every
//! tensor against [`schema`]: every missing, extra, misshapen or wrongly typed
//! tensor is reported by name in one error. Tensors are then read one at a
//! time ([`WeightFile::read_bytes`]: seek + read of that range only), so the
//! ~13 GB `paper` model never sits in host memory whole.
//!
//! Storage dtypes: F32, F16, BF16 (`[out, in]` layout, SPEC section 5);
//! dequantisation is exact (bf16 = `u32 << 16`).
//!
//! Random weights (`init-weights`): tensor `name` is drawn from
//! `SplitMix64(tensor_seed(seed, name))` with `u = 2 U(0,1] - 1`:
//! matrices `u sqrt(3 / fan_in)` (variance 1/fan_in: a linear layer keeps the
//! scale of its input), norm scales `1 + 0.1 u`, biases `0.02 u`, modulation
//! tables `0.1 u`, registers `u`. With these the residual streams grow from
//! rms ~1.0 to ~1.4 over 30 blocks and every block moves them; with
//! `u / sqrt(fan_in)` the blocks change the streams by under 1% in total
//! (see docs/DECISIONS.md). Values do not depend on the order tensors are
//! written in.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ewam_kernels::rng::SplitMix64;
use ewam_kernels::Dtype;

use super::config::Config;
use super::config::SUBTASK_EMBED;
use super::schema::{schema, Init, TensorSpec};
use crate::files::checkpoint::{check_headers, Checkpoint, Schema, Shards};
use crate::files::stfile::{self, Planned, StWriter};
use crate::files::strict::st_dtype;
use crate::tensor::{decode, encode};
use crate::{Error, Result};

/// Metadata key holding the config JSON.
pub const CONFIG_KEY: &str = "ewam.config";

/// One checked tensor of a weights file (the shared reader's record; one
/// shard).
pub use crate::files::checkpoint::TensorInfo;

/// An open, checked weights file. Tensors are read on demand, through the
/// shared [`Checkpoint`] it derefs to.
#[derive(Debug)]
pub struct WeightFile {
    path: PathBuf,
    config: Config,
    /// In schema order.
    ckpt: Checkpoint,
}

impl WeightFile {
    /// Open `path`, read and check its header (see the module docs).
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile> {
        let path = path.as_ref();
        let shards = Shards::file(path)?;
        let config = read_config(path, &shards.headers()[0])?;
        let expected = expected(&config, shards.headers())?;
        let ckpt = shards.check(&ewam_schema(&expected))?;
        Ok(WeightFile {
            path: path.to_path_buf(),
            config,
            ckpt,
        })
    }

    /// The checks of [`WeightFile::open`] on a parsed header (`path` names
    /// the file in errors): its `ewam.config`, validated, and every tensor
    /// against the config's schema, in schema order. No file access (the
    /// fuzz target `weights_header` drives it from bytes).
    pub fn check_header(path: &Path, header: &stfile::Header) -> Result<(Config, Vec<TensorInfo>)> {
        let config = read_config(path, header)?;
        let headers = std::slice::from_ref(header);
        let expected = expected(&config, headers)?;
        let tensors = check_headers(path, headers, None, &ewam_schema(&expected))?;
        Ok((config, tensors))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn config(&self) -> &Config {
        &self.config
    }
}

/// The shared reader's tensors, in schema order: `tensors()`,
/// `data_bytes()`, `info(name)`, `read_bytes(name)`, `read_f32(name)`.
impl std::ops::Deref for WeightFile {
    type Target = Checkpoint;

    fn deref(&self) -> &Checkpoint {
        &self.ckpt
    }
}

/// The policy's schema of `expected` for the shared reader.
fn ewam_schema(expected: &[(String, Vec<usize>)]) -> Schema<'_> {
    Schema {
        tensors: expected,
        ignored: &[],
        name: "the config's schema",
    }
}

/// `(name, shape)` of every tensor of `config`, in schema order, and the
/// subtask decoder's optional embedding `[vocab, vl.dim]` when the file has
/// one (its vocabulary is the file's; it must hold the start and end
/// tokens, SPEC section 12).
fn expected(config: &Config, headers: &[stfile::Header]) -> Result<Vec<(String, Vec<usize>)>> {
    let mut out: Vec<(String, Vec<usize>)> = schema(config)
        .into_iter()
        .map(|t| (t.name, t.shape))
        .collect();
    let Some(sub) = &config.subtask else {
        return Ok(out);
    };
    let embed = headers.iter().find_map(|h| h.entries.get(SUBTASK_EMBED));
    if let Some(e) = embed {
        let vocab = e.shape.first().copied().unwrap_or(0);
        sub.check_vocab(vocab, SUBTASK_EMBED)?;
        out.push((SUBTASK_EMBED.to_string(), vec![vocab, config.vl.dim]));
    }
    Ok(out)
}

/// The header's `ewam.config`, validated (`path` names the file in errors).
fn read_config(path: &Path, header: &stfile::Header) -> Result<Config> {
    let text = header.metadata.get(CONFIG_KEY).ok_or_else(|| Error::File {
        path: path.to_path_buf(),
        message: format!("no `{CONFIG_KEY}` in the safetensors metadata: not an ewam weights file"),
    })?;
    let config = Config::from_json_validated(text).map_err(|e| match e {
        Error::Config { field, message } => Error::Config {
            field,
            message: format!("{message} (in {} metadata `{CONFIG_KEY}`)", path.display()),
        },
        other => other,
    })?;
    Ok(config)
}

/// All tensors of a model dequantised to f32, by name (the CPU reference's
/// weights; fine for `tiny` and `small`, not meant for `paper`).
#[derive(Debug, Clone)]
pub struct Weights {
    pub config: Config,
    tensors: HashMap<String, Vec<f32>>,
}

impl Weights {
    /// Open, check and read a whole weights file.
    pub fn load(path: impl AsRef<Path>) -> Result<Weights> {
        Self::from_file(&WeightFile::open(path)?)
    }

    pub fn from_file(f: &WeightFile) -> Result<Weights> {
        let mut tensors = HashMap::with_capacity(f.tensors().len());
        for t in f.tensors() {
            tensors.insert(t.name.clone(), f.read_f32(&t.name)?);
        }
        Ok(Weights {
            config: f.config().clone(),
            tensors,
        })
    }

    /// In-memory weights; every schema tensor must be present with the right
    /// element count, and nothing else.
    pub fn from_tensors(config: Config, tensors: HashMap<String, Vec<f32>>) -> Result<Weights> {
        config.validate()?;
        let expected = schema(&config);
        for s in &expected {
            match tensors.get(&s.name) {
                None => return Err(tensor_err("weights", &s.name, "missing")),
                Some(v) if v.len() != s.numel() => {
                    return Err(tensor_err(
                        "weights",
                        &s.name,
                        format!("{} values, expected {:?}", v.len(), s.shape),
                    ))
                }
                _ => {}
            }
        }
        if tensors.len() != expected.len() {
            let known: std::collections::HashSet<&str> =
                expected.iter().map(|s| s.name.as_str()).collect();
            if let Some(extra) = tensors.keys().find(|k| !known.contains(k.as_str())) {
                return Err(tensor_err(
                    "weights",
                    extra,
                    "extra: not a tensor of this config",
                ));
            }
        }
        Ok(Weights { config, tensors })
    }

    /// The `init-weights` values for `config` and `seed`, rounded through
    /// `dtype`, in memory (what loading the written file gives).
    pub fn random(config: &Config, seed: u64, dtype: Dtype) -> Result<Weights> {
        config.validate()?;
        let mut tensors = HashMap::new();
        for s in schema(config) {
            let vals = init_values(&s, seed);
            let vals = decode(&encode(&vals, dtype), dtype, vals.len());
            tensors.insert(s.name, vals);
        }
        Ok(Weights {
            config: config.clone(),
            tensors,
        })
    }

    /// A tensor by name.
    pub fn get(&self, name: &str) -> Result<&[f32]> {
        self.tensors
            .get(name)
            .map(|v| v.as_slice())
            .ok_or_else(|| tensor_err("weights", name, "no such tensor in this model"))
    }

    pub fn get_mut(&mut self, name: &str) -> Result<&mut Vec<f32>> {
        self.tensors
            .get_mut(name)
            .ok_or_else(|| tensor_err("weights", name, "no such tensor in this model"))
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|k| k.as_str())
    }
}

fn tensor_err(file: &str, name: &str, message: impl Into<String>) -> Error {
    Error::Tensor {
        file: file.into(),
        name: name.into(),
        message: message.into(),
    }
}

/// The per-tensor seed: `seed` mixed with an FNV-1a hash of the name.
pub fn tensor_seed(seed: u64, name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    SplitMix64::new(seed ^ h).next_u64()
}

/// All values of tensor `spec`'s random initialisation (what
/// [`init_weights`] writes, before rounding to the storage dtype).
pub fn init_values(spec: &TensorSpec, seed: u64) -> Vec<f32> {
    let mut rng = SplitMix64::new(tensor_seed(seed, &spec.name));
    (0..spec.numel())
        .map(|_| init_scale(spec.init, 2.0 * rng.uniform() - 1.0) as f32)
        .collect()
}

/// Write a random-weights file for `config` (see the module docs) atomically.
/// Holds at most one chunk of one tensor in memory; draws a progress bar on
/// stderr when `progress`. Returns the file's data bytes.
pub fn init_weights(
    config: &Config,
    seed: u64,
    dtype: Dtype,
    out: &Path,
    progress: bool,
) -> Result<u64> {
    init_weights_with(config, None, seed, dtype, out, progress)
}

/// [`init_weights`], with a subtask decoder's own embedding
/// `subtask.embed_tokens.weight [vocab, vl.dim]` when `embed_vocab` is set
/// (a decoder without one reads the Qwen3-VL checkpoint's, SPEC section 12).
pub fn init_weights_with(
    config: &Config,
    embed_vocab: Option<usize>,
    seed: u64,
    dtype: Dtype,
    out: &Path,
    progress: bool,
) -> Result<u64> {
    config.validate()?;
    if let (Some(sub), Some(v)) = (&config.subtask, embed_vocab) {
        sub.check_vocab(v, "--subtask's embedding")?;
    }
    if dtype.shader_code().is_none() {
        return Err(Error::arg(
            "init-weights",
            "--dtype",
            "expected f32, f16 or bf16",
        ));
    }
    let mut specs = schema(config);
    if let (Some(_), Some(vocab)) = (&config.subtask, embed_vocab) {
        specs.push(TensorSpec {
            name: SUBTASK_EMBED.to_string(),
            shape: vec![vocab, config.vl.dim],
            init: Init::Matrix {
                fan_in: config.vl.dim,
            },
        });
    }
    let mut meta = BTreeMap::new();
    meta.insert(CONFIG_KEY.to_string(), config.to_json());
    meta.insert(
        "ewam.init".to_string(),
        format!("{{\"seed\": {seed}, \"dtype\": \"{}\"}}", dtype.name()),
    );
    write_random(&specs, &meta, seed, dtype, out, progress)
}

/// Stream deterministic random tensors of `specs` (each from its own
/// generator, [`tensor_seed`], scaled by its [`Init`]) into a safetensors
/// file at `out` with `meta`; returns the tensor bytes.
pub fn write_random(
    specs: &[TensorSpec],
    meta: &BTreeMap<String, String>,
    seed: u64,
    dtype: Dtype,
    out: &Path,
    progress: bool,
) -> Result<u64> {
    let plan: Vec<Planned> = specs
        .iter()
        .map(|s| Planned {
            name: s.name.clone(),
            dtype: st_dtype(dtype),
            shape: s.shape.clone(),
        })
        .collect();
    let total: u64 = specs
        .iter()
        .map(|s| (s.numel() * dtype.size()) as u64)
        .sum();
    let bar = if progress {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {bytes}/{total_bytes} {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };

    let mut w = StWriter::create(out, meta, &plan)?;
    const CHUNK: usize = 1 << 20;
    for s in specs {
        bar.set_message(s.name.clone());
        let n = s.numel();
        // One generator per tensor, consumed chunk by chunk.
        let mut rng = SplitMix64::new(tensor_seed(seed, &s.name));
        let mut done = 0;
        while done < n {
            let k = CHUNK.min(n - done);
            let vals: Vec<f32> = (0..k)
                .map(|_| init_scale(s.init, 2.0 * rng.uniform() - 1.0) as f32)
                .collect();
            let mut bytes = encode(&vals, dtype);
            bytes.truncate(k * dtype.size());
            w.write(&bytes)?;
            bar.inc(bytes.len() as u64);
            done += k;
        }
    }
    w.finish()?;
    bar.finish_and_clear();
    Ok(total)
}

fn init_scale(init: Init, u: f64) -> f64 {
    match init {
        Init::Matrix { fan_in } => u * (3.0 / fan_in as f64).sqrt(),
        Init::Norm => 1.0 + 0.1 * u,
        Init::Bias => 0.02 * u,
        Init::Modulation => 0.1 * u,
        Init::Registers => u,
    }
}
