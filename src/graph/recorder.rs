//! The op recorder: a model's forward declares symbolic buffers and records
//! kernel launches against them; nothing touches the device until
//! [`resolve`](super::resolve).
//!
//! A [`Val`] is a view (element offset and shape) of a declared buffer. Every
//! op is a typed launch description ([`super::ops`]) whose fields are `Val`s,
//! so the buffers an op touches are known from the recording itself: that is
//! what liveness is computed from.

use std::collections::HashMap;

use ewam_kernels::{Dtype, Error, Result, Tensor};

use super::kernel::Kernel;

/// Handle of a declared buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BufId(pub(crate) usize);

/// How long a buffer lives, which decides where its memory comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    /// Its own zeroed buffer for the plan's lifetime: inputs, residual
    /// streams, per-call tables, outputs.
    Persistent,
    /// Its own zeroed buffer, counted apart: K/V caches kept across steps.
    Cache,
    /// A temporary: shares memory, by liveness, with temporaries never live
    /// at the same time.
    Temporary,
    /// A tensor already on the device (a weight); not allocated.
    External,
}

/// What a buffer holds when the plan is built.
#[derive(Debug, Clone)]
pub(crate) enum Init {
    Zeros,
    F32(Vec<f32>),
    U32(Vec<u32>),
    Tensor(Tensor),
}

#[derive(Debug, Clone)]
pub(crate) struct BufDecl {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    pub class: Class,
    pub init: Init,
}

/// A symbolic tensor: `shape` elements from element `offset` of buffer `id`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Val {
    pub id: BufId,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub dtype: Dtype,
}

impl Val {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Size of dimension `i` counting from the end (0 = last).
    pub fn dim_from_end(&self, i: usize) -> usize {
        let n = self.shape.len();
        if i < n {
            self.shape[n - 1 - i]
        } else {
            1
        }
    }

    /// `shape` elements starting at element `start` of this view.
    pub fn slice(&self, start: usize, shape: &[usize]) -> Result<Val> {
        let len: usize = shape.iter().product();
        if start + len > self.numel() {
            return Err(Error::Internal(format!(
                "view {}..{} of a {:?} buffer view",
                start,
                start + len,
                self.shape
            )));
        }
        Ok(Val {
            offset: self.offset + start,
            shape: shape.to_vec(),
            ..self.clone()
        })
    }

    /// The view from column `col` of a row-major tensor to its end, flat (for
    /// writing Q, K and V into one fused buffer through a row map of ld > cols).
    pub fn cols(&self, col: usize) -> Result<Val> {
        self.slice(col, &[self.numel() - col])
    }

    /// Same elements, another shape of the same element count.
    pub fn reshape(&self, shape: &[usize]) -> Result<Val> {
        let n: usize = shape.iter().product();
        if n != self.numel() {
            return Err(Error::shape(
                "reshape",
                "graph value",
                format!("{n} elements"),
                &self.shape,
            ));
        }
        Ok(Val {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }
}

/// Index of a recorded op.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OpId(pub(crate) usize);

pub(crate) struct Op {
    pub section: &'static str,
    pub kernel: Box<dyn Kernel>,
}

/// Records buffers and ops. Ops go to the current section; a plan later
/// lays sections out into the dispatch lists it replays (see
/// [`super::resolve::Layout`]).
pub struct Graph {
    pub(crate) bufs: Vec<BufDecl>,
    pub(crate) ops: Vec<Op>,
    section: &'static str,
    pub(crate) marks: HashMap<String, OpId>,
    /// External tensors already declared, by buffer address and offset (a
    /// weight used by several ops is one buffer).
    externals: HashMap<(usize, u64), BufId>,
}

impl Default for Graph {
    fn default() -> Self {
        Self::new()
    }
}

impl Graph {
    pub fn new() -> Graph {
        Graph {
            bufs: Vec::new(),
            ops: Vec::new(),
            section: "main",
            marks: HashMap::new(),
            externals: HashMap::new(),
        }
    }

    fn declare(
        &mut self,
        name: &str,
        shape: &[usize],
        dtype: Dtype,
        class: Class,
        init: Init,
    ) -> Val {
        self.bufs.push(BufDecl {
            name: name.into(),
            shape: shape.to_vec(),
            dtype,
            class,
            init,
        });
        Val {
            id: BufId(self.bufs.len() - 1),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
        }
    }

    /// A persistent, zeroed buffer.
    pub fn persistent(&mut self, name: &str, shape: &[usize], dtype: Dtype) -> Val {
        self.declare(name, shape, dtype, Class::Persistent, Init::Zeros)
    }

    /// A persistent f32 buffer holding `data` (tables built on the host).
    pub fn constant_f32(&mut self, name: &str, shape: &[usize], data: Vec<f32>) -> Val {
        self.declare(name, shape, Dtype::F32, Class::Persistent, Init::F32(data))
    }

    /// A persistent u32 buffer holding `data`.
    pub fn constant_u32(&mut self, name: &str, shape: &[usize], data: Vec<u32>) -> Val {
        self.declare(name, shape, Dtype::U32, Class::Persistent, Init::U32(data))
    }

    /// A zeroed cache buffer (kept across steps, counted as cache memory).
    pub fn cache(&mut self, name: &str, shape: &[usize], dtype: Dtype) -> Val {
        self.declare(name, shape, dtype, Class::Cache, Init::Zeros)
    }

    /// A temporary, placed by liveness.
    pub fn temp(&mut self, name: &str, shape: &[usize], dtype: Dtype) -> Val {
        self.declare(name, shape, dtype, Class::Temporary, Init::Zeros)
    }

    /// A tensor already on the device (a weight).
    pub fn external(&mut self, t: &Tensor) -> Val {
        let key = (std::sync::Arc::as_ptr(&t.buffer) as usize, t.offset);
        if let Some(&id) = self.externals.get(&key) {
            if self.bufs[id.0].shape == t.shape && self.bufs[id.0].dtype == t.dtype {
                return Val {
                    id,
                    offset: 0,
                    shape: t.shape.clone(),
                    dtype: t.dtype,
                };
            }
        }
        let v = self.declare(
            &t.name,
            &t.shape,
            t.dtype,
            Class::External,
            Init::Tensor(t.clone()),
        );
        self.externals.insert(key, v.id);
        v
    }

    /// Record the following ops into `section`.
    pub fn section(&mut self, section: &'static str) {
        self.section = section;
    }

    /// Record one launch.
    pub fn op(&mut self, kernel: impl Kernel + 'static) -> OpId {
        self.ops.push(Op {
            section: self.section,
            kernel: Box::new(kernel),
        });
        OpId(self.ops.len() - 1)
    }

    /// Name the last recorded op, so the executor can find its dispatch.
    pub fn mark(&mut self, name: impl Into<String>) -> Result<()> {
        let last = self
            .ops
            .len()
            .checked_sub(1)
            .ok_or_else(|| Error::Internal("mark before any op".into()))?;
        if self.marks.insert(name.into(), OpId(last)).is_some() {
            return Err(Error::Internal("a mark named twice".into()));
        }
        Ok(())
    }
}
