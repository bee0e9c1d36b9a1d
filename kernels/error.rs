//! The one error type of ewam-wgpu.
//!
//! Every variant carries what a user needs to fix the problem: the kernel and
//! argument, the tensor or config field, the expected and actual shape, or the
//! adapter limit at fault. Nothing in the engine panics on bad input, device
//! errors or bad files; it returns one of these.

use std::path::PathBuf;

/// Result alias used across the engine.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Which kind of wgpu error scope caught a device error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GpuErrorKind {
    Validation,
    OutOfMemory,
    Internal,
}

impl std::fmt::Display for GpuErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            GpuErrorKind::Validation => "validation error",
            GpuErrorKind::OutOfMemory => "out of memory",
            GpuErrorKind::Internal => "internal error",
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No adapter could be created at all (no Vulkan/Metal/DX12 driver).
    #[error("no GPU adapter available: {reason}")]
    NoAdapter { reason: String },

    /// `--adapter NAME` matched none of the adapters present.
    #[error("no adapter name contains {wanted:?}; available: {available}")]
    AdapterNotFound { wanted: String, available: String },

    /// `request_device` failed.
    #[error("could not open a device on adapter {adapter:?}: {message}")]
    Device { adapter: String, message: String },

    /// An error caught by a wgpu error scope (or the uncaptured-error hook).
    #[error("GPU {kind} in {context}: {message}")]
    Gpu {
        context: String,
        kind: GpuErrorKind,
        message: String,
    },

    /// A size that exceeds an adapter limit.
    #[error(
        "{kernel}: argument `{argument}` needs {value}, over the adapter limit {limit} = {max}"
    )]
    Limit {
        kernel: String,
        argument: String,
        limit: &'static str,
        value: u64,
        max: u64,
    },

    /// An optional device feature that a requested path needs.
    #[error("{kernel}: needs device feature {feature}, which adapter {adapter:?} lacks")]
    MissingFeature {
        kernel: String,
        feature: &'static str,
        adapter: String,
    },

    /// A tensor argument of the wrong shape.
    #[error("{kernel}: argument `{argument}` has shape {actual:?}, expected {expected}")]
    Shape {
        kernel: String,
        argument: String,
        expected: String,
        actual: Vec<usize>,
    },

    /// A tensor argument of the wrong storage type.
    #[error("{kernel}: argument `{argument}` has dtype {actual}, expected {expected}")]
    Dtype {
        kernel: String,
        argument: String,
        expected: String,
        actual: String,
    },

    /// Any other invalid argument to a kernel, plan or command.
    #[error("{context}: invalid `{argument}`: {message}")]
    Argument {
        context: String,
        argument: String,
        message: String,
    },

    /// A model configuration field that fails validation.
    #[error("config field `{field}`: {message}")]
    Config { field: String, message: String },

    /// A named tensor of a weights file or input file that is missing, extra,
    /// misshapen, of a wrong dtype or holding non-finite values.
    #[error("{file}: tensor `{name}`: {message}")]
    Tensor {
        file: String,
        name: String,
        message: String,
    },

    /// A file that is not a readable safetensors file (truncated, bad header, no config).
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },

    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A call whose results hold NaN or infinite values: the outputs and
    /// samples at fault (and, when activations were checked, the first
    /// step, block and stream that went non-finite) are in the message.
    #[error("non-finite result: {message}")]
    NonFinite {
        outputs: Vec<String>,
        samples: Vec<usize>,
        message: String,
    },

    /// A condition that breaks an engine invariant (a bug, not bad input).
    #[error("internal: {0}")]
    Internal(String),
}

impl Error {
    /// Shorthand for [`Error::Argument`].
    pub fn arg(
        context: impl Into<String>,
        argument: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Argument {
            context: context.into(),
            argument: argument.into(),
            message: message.into(),
        }
    }

    /// Shorthand for [`Error::Shape`].
    pub fn shape(
        kernel: impl Into<String>,
        argument: impl Into<String>,
        expected: impl Into<String>,
        actual: &[usize],
    ) -> Self {
        Error::Shape {
            kernel: kernel.into(),
            argument: argument.into(),
            expected: expected.into(),
            actual: actual.to_vec(),
        }
    }

    /// Shorthand for [`Error::Config`].
    pub fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config {
            field: field.into(),
            message: message.into(),
        }
    }
}
