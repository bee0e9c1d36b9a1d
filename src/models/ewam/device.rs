//! Weights on the device, stored as they are in the file, or as f16 for the
//! matrix units (the context's precision f16: every tensor converted at
//! upload, a value outside f16's range an error naming the tensor).
//!
//! Each tensor of a [`WeightFile`] is read from disk alone, uploaded into
//! its own buffer in its stored dtype (f32, f16 or bf16; never widened) and
//! dropped from host memory before the next one is read, so a ~10 GB bf16
//! `paper` checkpoint is never held twice. wgpu stages `write_buffer` data
//! until the next submit, so the upload flushes the queue every
//! [`FLUSH_BYTES`] to keep that staging memory bounded.

use std::collections::HashMap;

use ewam_kernels::{Dtype, Error, Gpu, Precision, Result, Tensor};
use indicatif::{ProgressBar, ProgressStyle};

use super::checkpoint::WeightFile;
use super::config::Config;
use crate::context::Context;
use crate::tensor::decode;

/// Upload bytes between queue flushes.
pub const FLUSH_BYTES: u64 = 256 << 20;

/// The model's tensors on the device, by SPEC name.
#[derive(Debug)]
pub struct DeviceWeights {
    pub config: Config,
    tensors: HashMap<String, Tensor>,
    /// Device bytes of all weights.
    pub bytes: u64,
}

/// Largest finite f16.
const F16_MAX: f32 = 65504.0;

/// `values` checked to fit f16 (the matrix units' operand type): a finite
/// value beyond f16's range would become an infinity, so it is an error
/// naming the tensor. Non-finite values pass as they are.
fn to_f16_range(name: &str, values: Vec<f32>) -> Result<Vec<f32>> {
    if let Some((i, v)) = values
        .iter()
        .enumerate()
        .find(|(_, v)| v.is_finite() && v.abs() > F16_MAX)
    {
        return Err(Error::Tensor {
            file: "device weights".into(),
            name: name.into(),
            message: format!(
                "element {i} = {v:e} is outside f16's range (+-{F16_MAX}); the f16 precision \
                 holds weights as f16: run this model with --precision f32"
            ),
        });
    }
    Ok(values)
}

/// A progress bar over `total` bytes on stderr (hidden unless `progress`).
pub fn upload_bar(label: &str, total: u64, progress: bool) -> Result<ProgressBar> {
    if !progress {
        return Ok(ProgressBar::hidden());
    }
    let b = ProgressBar::new(total);
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{label} {{bar:40}} {{bytes}}/{{total_bytes}} {{eta}}"
        ))
        .map_err(|e| Error::Internal(e.to_string()))?,
    );
    Ok(b)
}

/// One tensor of a checkpoint to upload.
#[derive(Debug, Clone, Copy)]
pub struct Stored<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    /// As stored in the file.
    pub dtype: Dtype,
    /// Bytes in the file.
    pub bytes: u64,
}

/// The groups of `groups` whose members are all in `tensors`, share a
/// stored dtype and each occupy whole 4-byte words on the device: the name
/// of every member mapped to (group, byte offset in the group's buffer),
/// and each group's byte size.
fn place_groups(
    tensors: &[Stored<'_>],
    groups: &[Vec<String>],
    device_dtype: impl Fn(Dtype) -> Dtype,
) -> (HashMap<String, (usize, u64)>, Vec<u64>) {
    let by_name: HashMap<&str, &Stored<'_>> = tensors.iter().map(|t| (t.name, t)).collect();
    let (mut place, mut sizes) = (HashMap::new(), Vec::new());
    for grp in groups {
        let members: Option<Vec<&Stored<'_>>> = grp
            .iter()
            .map(|n| by_name.get(n.as_str()).copied())
            .collect();
        let Some(members) = members else { continue };
        let Some(first) = members.first() else {
            continue;
        };
        let dt = device_dtype(first.dtype);
        let bytes = |t: &Stored<'_>| (t.shape.iter().product::<usize>() * dt.size()) as u64;
        if members.len() < 2
            || members
                .iter()
                .any(|t| t.dtype != first.dtype || bytes(t) % 4 != 0)
        {
            continue;
        }
        let mut off = 0u64;
        for t in &members {
            place.insert(t.name.to_string(), (sizes.len(), off));
            off += bytes(t);
        }
        sizes.push(off);
    }
    (place, sizes)
}

/// Upload `tensors` one at a time (`read` fetches each one's stored bytes),
/// each in its stored dtype, or as f16 under the f16 precision, flushing
/// the queue every [`FLUSH_BYTES`]; a progress bar labelled `label` when
/// `progress`. The members of each of `groups` (names, in order) are placed
/// side by side in one buffer, so that one launch can read them as one
/// tensor ([`DeviceWeights::fused`]: a block's Q, K and V weights in one
/// GEMM); a group with a member missing or of another dtype is uploaded
/// tensor by tensor. Returns the device tensors by name and their device
/// bytes.
pub fn upload_all(
    ctx: &Context,
    label: &str,
    tensors: &[Stored<'_>],
    groups: &[Vec<String>],
    mut read: impl FnMut(&str) -> Result<Vec<u8>>,
    progress: bool,
) -> Result<(HashMap<String, Tensor>, u64)> {
    let total = tensors.iter().map(|t| t.bytes).sum();
    let bar = upload_bar(label, total, progress)?;
    let as_f16 = ctx.precision() == Precision::F16;
    let device_dtype = |d: Dtype| if as_f16 { Dtype::F16 } else { d };
    let (place, sizes) = place_groups(tensors, groups, device_dtype);
    let mut group_bufs: Vec<Option<Tensor>> = vec![None; sizes.len()];
    let (mut out, mut bytes, mut since_flush) = (HashMap::new(), 0u64, 0u64);
    for info in tensors {
        let data = read(info.name)?;
        let dt = device_dtype(info.dtype);
        let encoded = if dt != info.dtype {
            let n = info.shape.iter().product();
            let values = to_f16_range(info.name, decode(&data, info.dtype, n))?;
            crate::tensor::encode(&values, Dtype::F16)
        } else {
            data
        };
        let t = match place.get(info.name) {
            Some(&(gi, off)) => {
                if group_bufs[gi].is_none() {
                    let words = (sizes[gi] / 4) as usize;
                    group_bufs[gi] = Some(ctx.empty(info.name, &[words], Dtype::U32)?);
                }
                let buf = group_bufs[gi].as_ref().expect("allocated above");
                let t = Tensor {
                    buffer: buf.buffer.clone(),
                    offset: buf.offset + off,
                    shape: info.shape.to_vec(),
                    dtype: dt,
                    name: info.name.into(),
                };
                ctx.write_bytes(&t, &encoded)?;
                t
            }
            None => ctx.upload_bytes(info.name, info.shape, dt, &encoded)?,
        };
        since_flush += encoded.len() as u64;
        bytes += t.byte_size();
        bar.inc(info.bytes);
        drop(encoded);
        if since_flush >= FLUSH_BYTES {
            ctx.flush(label)?;
            since_flush = 0;
        }
        out.insert(info.name.to_string(), t);
    }
    ctx.flush(label)?;
    bar.finish_and_clear();
    Ok((out, bytes))
}

/// The tensors uploaded side by side for one launch each: per block of
/// every stream the self-attention's Q, K and V weights and biases (one
/// GEMM for Q, K and V; K and V alone for the cached streams), and the text
/// cross-attention's K and V.
pub fn fused_groups(cfg: &Config) -> Vec<Vec<String>> {
    let mut g = Vec::new();
    for l in 0..cfg.layers {
        for s in ["video", "action", "vl"] {
            for part in ["weight", "bias"] {
                g.push(
                    ["q", "k", "v"]
                        .map(|x| format!("{s}.blocks.{l}.self_attn.{x}.{part}"))
                        .to_vec(),
                );
            }
        }
        for part in ["weight", "bias"] {
            g.push(
                ["k", "v"]
                    .map(|x| format!("video.blocks.{l}.cross_attn.{x}.{part}"))
                    .to_vec(),
            );
        }
    }
    g
}

impl DeviceWeights {
    /// Upload every tensor of `file`; a progress bar on stderr when `progress`.
    pub fn upload(ctx: &Context, file: &WeightFile, progress: bool) -> Result<DeviceWeights> {
        let stored: Vec<Stored<'_>> = file
            .tensors()
            .iter()
            .map(|t| Stored {
                name: &t.name,
                shape: &t.shape,
                dtype: t.dtype,
                bytes: (t.numel() * t.dtype.size()) as u64,
            })
            .collect();
        let (tensors, bytes) = upload_all(
            ctx,
            "uploading weights",
            &stored,
            &fused_groups(file.config()),
            |n| file.read_bytes(n),
            progress,
        )?;
        Ok(DeviceWeights {
            config: file.config().clone(),
            tensors,
            bytes,
        })
    }

    /// Placeholder weights of `config` for building plans without the
    /// weights (the plan report, `ewam plan`): every tensor of the schema,
    /// stored as `stored` (f16 under the f16 precision), as a view of ONE
    /// shared buffer, the members of each fused group side by side as the
    /// upload places them. Launches bind them as they would the real
    /// weights; running them computes nothing meaningful.
    pub fn placeholder(ctx: &Context, config: &Config, stored: Dtype) -> Result<DeviceWeights> {
        let dt = if ctx.precision() == Precision::F16 {
            Dtype::F16
        } else {
            stored
        };
        let specs = super::schema::schema(config);
        let stored_specs: Vec<Stored<'_>> = specs
            .iter()
            .map(|t| Stored {
                name: &t.name,
                shape: &t.shape,
                dtype: dt,
                bytes: dt.bytes_for(t.numel()),
            })
            .collect();
        let (place, sizes) = place_groups(&stored_specs, &fused_groups(config), |d| d);
        let largest = specs
            .iter()
            .map(|t| dt.bytes_for(t.numel()))
            .chain(sizes.iter().copied())
            .max()
            .unwrap_or(4);
        let shared = ctx.empty(
            "placeholder weights",
            &[(largest.div_ceil(4)) as usize],
            Dtype::U32,
        )?;
        let mut tensors = HashMap::new();
        let mut bytes = 0;
        for t in &specs {
            let offset = place.get(&t.name).map_or(0, |&(_, off)| off);
            let view = Tensor {
                buffer: shared.buffer.clone(),
                offset,
                shape: t.shape.clone(),
                dtype: dt,
                name: t.name.as_str().into(),
            };
            bytes += view.byte_size();
            tensors.insert(t.name.clone(), view);
        }
        Ok(DeviceWeights {
            config: config.clone(),
            tensors,
            bytes,
        })
    }

    /// A tensor by name.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| Error::Tensor {
            file: "device weights".into(),
            name: name.into(),
            message: "not in the model".into(),
        })
    }

    /// Add a tensor that lives on this device under `name` (the subtask
    /// decoder's embedding from a Qwen3-VL checkpoint, whose bytes that
    /// engine holds: not counted in [`DeviceWeights::bytes`]); it replaces
    /// one of the same name.
    pub fn insert(&mut self, name: &str, t: Tensor) {
        self.tensors.insert(name.to_string(), t);
    }

    /// The tensor if the model has it (optional tensors: cross-attention, phase head).
    pub fn opt(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// `names` read as one tensor (their rows stacked: `[sum of rows,
    /// ...]`), when the upload placed them side by side in one buffer
    /// ([`fused_groups`]); `None` otherwise.
    pub fn fused(&self, names: &[&str]) -> Option<Tensor> {
        let ts: Vec<&Tensor> = names
            .iter()
            .map(|n| self.tensors.get(*n))
            .collect::<Option<_>>()?;
        let first = *ts.first()?;
        let tail = &first.shape[1..];
        let mut end = first.offset;
        for t in &ts {
            let adjacent = std::sync::Arc::ptr_eq(&t.buffer, &first.buffer)
                && t.offset == end
                && t.dtype == first.dtype
                && t.shape.len() == first.shape.len()
                && t.shape[1..] == *tail;
            if !adjacent {
                return None;
            }
            end += t.byte_size();
        }
        let mut shape = first.shape.clone();
        shape[0] = ts.iter().map(|t| t.shape[0]).sum();
        Some(Tensor {
            buffer: first.buffer.clone(),
            offset: first.offset,
            shape,
            dtype: first.dtype,
            name: names.join("+").into(),
        })
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }
}

impl Context {
    /// Submit nothing and wait: frees the staging memory of earlier
    /// `write_buffer` calls.
    pub fn flush(&self, label: &str) -> Result<()> {
        let idx = ewam_kernels::gpu::scoped(self.device(), label, || self.queue().submit([]))?;
        self.wait(label, Some(idx))
    }
}
