//! The op recorder: a model's forward declares symbolic buffers and records
//! kernel launches against them; nothing touches the device until
//! [`resolve`](super::resolve).
//!
//! A [`Val`] is a view (element offset and shape) of a declared buffer. Every
//! op is a typed launch description ([`super::ops`]) whose fields are `Val`s,
//! so the buffers an op touches are known from the recording itself: that is
//! what liveness is computed from.
//!
//! Names nest: [`Graph::scope`] pushes a name onto the recorder's scope
//! path, and every launch recorded and every buffer declared inside is
//! named by that path and its own short name, joined by dots, as the
//! checkpoints name weights:
//!
//! ```ignore
//! g.scope(("blocks", 3), |g| {
//!     g.op(Norm::rms("norm", &x, &h, &w.norm));        // "blocks.3.norm"
//!     g.scope("self_attn", |g| {
//!         let q = g.temp("q", &[m, hd], Dtype::F32);    // buffer "blocks.3.self_attn.q"
//!         g.op(linear("q_proj", &h, &w.q, &q, m));      // "blocks.3.self_attn.q_proj"
//!         Ok(())
//!     })
//! })?;
//! ```

use std::collections::HashMap;
use std::fmt::Write;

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
    /// The scope path launches and buffers are named under (`vl.visual.blocks.3`).
    path: String,
}

/// The name of a launch or buffer that is its scope itself: it is named by
/// the scope's path alone (the attention core of `attentions.0`).
pub const HERE: &str = "";

/// The name of a scope: `"mlp"`, `"self_attn"`, or `("blocks", 3)` for
/// `blocks.3`.
pub trait ScopeName {
    fn push_onto(&self, path: &mut String);
}

impl ScopeName for &str {
    fn push_onto(&self, path: &mut String) {
        path.push_str(self);
    }
}

impl ScopeName for (&str, usize) {
    fn push_onto(&self, path: &mut String) {
        let _ = write!(path, "{}.{}", self.0, self.1);
    }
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
            path: String::new(),
        }
    }

    /// Record what `f` records under `name`: the launches' labels and the
    /// buffers' names inside are `{path}.{name}.{their own}`.
    pub fn scope<R>(
        &mut self,
        name: impl ScopeName,
        f: impl FnOnce(&mut Graph) -> Result<R>,
    ) -> Result<R> {
        let len = self.path.len();
        if len > 0 {
            self.path.push('.');
        }
        name.push_onto(&mut self.path);
        let r = f(self);
        self.path.truncate(len);
        r
    }

    /// Record what `f` records outside every scope (names that are no
    /// module's, such as a trace's fixture keys).
    pub fn unscoped<R>(&mut self, f: impl FnOnce(&mut Graph) -> R) -> R {
        let path = std::mem::take(&mut self.path);
        let r = f(self);
        self.path = path;
        r
    }

    /// `name` under the current scope: `{path}.{name}`, the path alone for
    /// [`HERE`], `name` alone outside every scope.
    pub fn name(&self, name: &str) -> String {
        match (self.path.as_str(), name) {
            ("", name) => name.into(),
            (path, "") => path.into(),
            (path, name) => format!("{path}.{name}"),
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
            name: self.name(name),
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
        // A weight keeps its checkpoint name, in whatever scope it is used.
        let v = self.unscoped(|g| {
            g.declare(
                &t.name,
                &t.shape,
                t.dtype,
                Class::External,
                Init::Tensor(t.clone()),
            )
        });
        self.externals.insert(key, v.id);
        v
    }

    /// Record the following ops into `section`.
    pub fn section(&mut self, section: &'static str) {
        self.section = section;
    }

    /// Record one launch, labelled by the current scope and its own label
    /// ([`Graph::name`]).
    pub fn op(&mut self, kernel: impl Kernel + 'static) -> OpId {
        let kernel = self.named(kernel);
        self.push(Box::new(kernel))
    }

    /// [`Graph::op`], handing back the launch as recorded (its full label):
    /// for a launch the executor rebuilds per call.
    pub fn op_kept<K: Kernel + Clone + 'static>(&mut self, kernel: K) -> K {
        let kernel = self.named(kernel);
        self.push(Box::new(kernel.clone()));
        kernel
    }

    fn named<K: Kernel>(&self, mut kernel: K) -> K {
        *kernel.label_mut() = self.name(kernel.label());
        kernel
    }

    fn push(&mut self, kernel: Box<dyn Kernel>) -> OpId {
        self.ops.push(Op {
            section: self.section,
            kernel,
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
