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

use super::config::Config;
use super::weights::WeightFile;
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

/// Upload `tensors` one at a time (`read` fetches each one's stored bytes),
/// each in its stored dtype, or as f16 under the f16 precision, flushing
/// the queue every [`FLUSH_BYTES`]; a progress bar labelled `label` when
/// `progress`. Returns the device tensors by name and their device bytes.
pub fn upload_all(
    ctx: &Context,
    label: &str,
    tensors: &[Stored<'_>],
    mut read: impl FnMut(&str) -> Result<Vec<u8>>,
    progress: bool,
) -> Result<(HashMap<String, Tensor>, u64)> {
    let total = tensors.iter().map(|t| t.bytes).sum();
    let bar = upload_bar(label, total, progress)?;
    let as_f16 = ctx.precision() == Precision::F16;
    let (mut out, mut bytes, mut since_flush) = (HashMap::new(), 0u64, 0u64);
    for info in tensors {
        let data = read(info.name)?;
        let t = if as_f16 && info.dtype != Dtype::F16 {
            let n = info.shape.iter().product();
            let values = to_f16_range(info.name, decode(&data, info.dtype, n))?;
            ctx.upload(info.name, info.shape, Dtype::F16, &values)?
        } else {
            ctx.upload_bytes(info.name, info.shape, info.dtype, &data)?
        };
        since_flush += data.len() as u64;
        bytes += t.byte_size();
        bar.inc(data.len() as u64);
        drop(data);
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
            |n| file.read_bytes(n),
            progress,
        )?;
        Ok(DeviceWeights {
            config: file.config().clone(),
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

    /// The tensor if the model has it (optional tensors: cross-attention, phase head).
    pub fn opt(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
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
