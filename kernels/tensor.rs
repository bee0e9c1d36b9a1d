//! GPU tensors: a buffer range with a shape and a storage dtype.
//!
//! Half-precision tensors (f16, bf16) are packed two elements per u32 word,
//! element 2i in the low 16 bits; shaders decode them on load. Byte sizes are
//! rounded up to whole words so every tensor is bindable.

use std::sync::Arc;

use crate::error::{Error, Result};

/// Storage type of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Dtype {
    F32,
    F16,
    BF16,
    U32,
}

impl Dtype {
    /// Bytes per element (half types are 2 even though words hold two).
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 | Dtype::U32 => 4,
            Dtype::F16 | Dtype::BF16 => 2,
        }
    }

    /// The shader code for weight-like bindings: 0 f32, 1 f16, 2 bf16.
    pub fn shader_code(self) -> Option<u32> {
        match self {
            Dtype::F32 => Some(0),
            Dtype::F16 => Some(1),
            Dtype::BF16 => Some(2),
            Dtype::U32 => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::BF16 => "bf16",
            Dtype::U32 => "u32",
        }
    }

    /// Parse `f32`, `f16` or `bf16` (the weight dtypes a user may ask for).
    pub fn parse_weight(s: &str) -> Result<Dtype> {
        match s {
            "f32" => Ok(Dtype::F32),
            "f16" => Ok(Dtype::F16),
            "bf16" => Ok(Dtype::BF16),
            _ => Err(Error::arg("dtype", s, "expected one of f32, f16, bf16")),
        }
    }

    /// Bytes needed for `n` elements, rounded up to whole 4-byte words.
    pub fn bytes_for(self, n: usize) -> u64 {
        ((n * self.size()).div_ceil(4) * 4) as u64
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A typed view of (part of) a GPU buffer. Cheap to clone.
#[derive(Clone, Debug)]
pub struct Tensor {
    pub buffer: Arc<wgpu::Buffer>,
    /// Byte offset of element 0 in `buffer`; a multiple of 4.
    pub offset: u64,
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    pub name: Arc<str>,
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Bytes the elements occupy, rounded up to whole words.
    pub fn byte_size(&self) -> u64 {
        self.dtype.bytes_for(self.numel())
    }

    /// Size of dimension `i` counting from the end (0 = last).
    pub fn dim_from_end(&self, i: usize) -> usize {
        if i < self.shape.len() {
            self.shape[self.shape.len() - 1 - i]
        } else {
            1
        }
    }

    /// Same storage, different shape with the same element count.
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        if n != self.numel() {
            return Err(Error::shape(
                "reshape",
                &*self.name,
                format!("{} elements", n),
                &self.shape,
            ));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }

    /// A contiguous sub-range of `len` elements starting at element `start`,
    /// with the given shape. For half dtypes `start` must be even.
    pub fn slice(&self, start: usize, shape: &[usize], name: &str) -> Result<Tensor> {
        let len: usize = shape.iter().product();
        if start + len > self.numel() {
            return Err(Error::arg(
                "slice",
                &*self.name,
                format!(
                    "range {}..{} beyond {} elements",
                    start,
                    start + len,
                    self.numel()
                ),
            ));
        }
        if (start * self.dtype.size()) % 4 != 0 {
            return Err(Error::arg(
                "slice",
                &*self.name,
                format!(
                    "start element {start} is not word aligned for {}",
                    self.dtype
                ),
            ));
        }
        Ok(Tensor {
            buffer: self.buffer.clone(),
            offset: self.offset + (start * self.dtype.size()) as u64,
            shape: shape.to_vec(),
            dtype: self.dtype,
            name: name.into(),
        })
    }

    /// Check the dtype, naming the kernel and argument on failure.
    pub fn expect_dtype(&self, kernel: &str, argument: &str, allowed: &[Dtype]) -> Result<()> {
        if allowed.contains(&self.dtype) {
            return Ok(());
        }
        Err(Error::Dtype {
            kernel: kernel.into(),
            argument: argument.into(),
            expected: allowed
                .iter()
                .map(|d| d.name())
                .collect::<Vec<_>>()
                .join(" or "),
            actual: self.dtype.name().into(),
        })
    }

    /// Check that the tensor holds at least `n` elements.
    pub fn expect_len(&self, kernel: &str, argument: &str, n: usize) -> Result<()> {
        if self.numel() >= n {
            return Ok(());
        }
        Err(Error::shape(
            kernel,
            argument,
            format!("at least {n} elements"),
            &self.shape,
        ))
    }
}
