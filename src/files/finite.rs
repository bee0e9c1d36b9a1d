//! `ewam check-weights`: a scan of a checkpoint (any model's: the policy's
//! weights file, a Qwen3-VL or a Wan2.2 VAE directory, read through
//! [`super::checkpoint`]) for NaN and infinite values, tensor by tensor
//! (one tensor in memory at a time), on the stored bits of each dtype, so a
//! half-precision Inf is found without widening.

use super::checkpoint::Checkpoint;
use crate::kernels::Dtype;
use crate::{Error, Result};

/// A tensor holding non-finite values.
#[derive(Debug, Clone, PartialEq)]
pub struct NonFiniteTensor {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Non-finite values, and the flat index of the first.
    pub count: usize,
    pub first: usize,
    /// NaN, +Inf or -Inf: the first one's kind.
    pub first_kind: &'static str,
}

/// The kind of a stored value: `None` when finite.
fn kind(bits: u32, dtype: Dtype) -> Option<&'static str> {
    let (exp, mant, sign) = match dtype {
        Dtype::F32 => (0x7f80_0000, 0x007f_ffff, 0x8000_0000),
        Dtype::BF16 => (0x7f80, 0x007f, 0x8000),
        Dtype::F16 => (0x7c00, 0x03ff, 0x8000),
        Dtype::U32 => return None,
    };
    if bits & exp != exp {
        None
    } else if bits & mant != 0 {
        Some("NaN")
    } else if bits & sign != 0 {
        Some("-Inf")
    } else {
        Some("+Inf")
    }
}

/// Count the non-finite values of one tensor's raw storage.
pub fn scan_bytes(bytes: &[u8], dtype: Dtype) -> Option<(usize, usize, &'static str)> {
    let word = dtype.size();
    let mut found: Option<(usize, usize, &'static str)> = None;
    for (i, c) in bytes.chunks_exact(word).enumerate() {
        let bits = match word {
            4 => u32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            _ => u16::from_le_bytes([c[0], c[1]]) as u32,
        };
        if let Some(k) = kind(bits, dtype) {
            match &mut found {
                Some(f) => f.0 += 1,
                None => found = Some((1, i, k)),
            }
        }
    }
    found
}

/// Every tensor of `file` that holds non-finite values, in schema order.
pub fn scan(file: &Checkpoint) -> Result<Vec<NonFiniteTensor>> {
    let mut out = Vec::new();
    for t in file.tensors() {
        let bytes = file.read_bytes(&t.name)?;
        if let Some((count, first, first_kind)) = scan_bytes(&bytes, t.dtype) {
            out.push(NonFiniteTensor {
                name: t.name.clone(),
                dtype: t.dtype,
                shape: t.shape.clone(),
                count,
                first,
                first_kind,
            });
        }
    }
    Ok(out)
}

/// One line per bad tensor.
pub fn describe(t: &NonFiniteTensor) -> String {
    let numel: usize = t.shape.iter().product();
    format!(
        "tensor `{}` {:?} {}: {} non-finite of {numel}, first at flat index {} ({})",
        t.name,
        t.shape,
        t.dtype.name(),
        t.count,
        t.first,
        t.first_kind
    )
}

/// `--check-weights` and `ewam check-weights`: an error naming the file and
/// every tensor that holds NaN or Inf.
pub fn check(file: &Checkpoint) -> Result<()> {
    verdict(file, &scan(file)?)
}

/// `Ok` when `bad` (the scan of `file`) is empty, else the error of [`check`].
pub fn verdict(file: &Checkpoint, bad: &[NonFiniteTensor]) -> Result<()> {
    if bad.is_empty() {
        return Ok(());
    }
    let lines: Vec<String> = bad.iter().map(describe).collect();
    Err(Error::File {
        path: file.label().to_path_buf(),
        message: format!(
            "{} of {} tensors hold non-finite values: {}",
            bad.len(),
            file.tensors().len(),
            lines.join("; ")
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::{bf16, f16};

    #[test]
    fn every_dtype_finds_nan_and_both_infinities() {
        let f32s = [1.0f32, f32::NAN, -f32::INFINITY, f32::MAX, f32::INFINITY];
        let b: Vec<u8> = f32s.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(scan_bytes(&b, Dtype::F32), Some((3, 1, "NaN")));
        let h: Vec<u8> = [1.0f32, 65504.0, f32::NEG_INFINITY, f32::NAN]
            .iter()
            .flat_map(|&v| f16::from_f32(v).to_bits().to_le_bytes())
            .collect();
        assert_eq!(scan_bytes(&h, Dtype::F16), Some((2, 2, "-Inf")));
        let bh: Vec<u8> = [0.5f32, 3e38, f32::INFINITY]
            .iter()
            .flat_map(|&v| bf16::from_f32(v).to_bits().to_le_bytes())
            .collect();
        assert_eq!(scan_bytes(&bh, Dtype::BF16), Some((1, 2, "+Inf")));
        let fine: Vec<u8> = [0.0f32, -0.0, 1e-40]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(scan_bytes(&fine, Dtype::F32), None);
    }
}
