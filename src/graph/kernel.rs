//! What every graph op is, and what every op's implementation shares.
//!
//! An op is a [`Kernel`]: a label, the buffers it binds (what liveness is
//! computed from) and its launch on the resolved tensors. Each op writes
//! only its launch; [`binds!`] writes the rest from the op's fields:
//!
//! ```ignore
//! impl Kernel for Swiglu {
//!     binds!(x, y);
//!     fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
//!         let [x, y] = env.ts([&self.x, &self.y])?;
//!         Ok(vec![swiglu_gpu(ctx, &SwigluArgs { label: &self.label, x: &x, y: &y, .. })?])
//!     }
//! }
//! ```
//!
//! The launcher prologue of `build` is [`Env::ts`] / [`Env::opt`] (the
//! tensors behind the op's values) and, for ops whose builders must set
//! something, [`require`].

use ewam_kernels::{Dispatch, Error, Result};

use super::recorder::{BufId, Val};
use super::resolve::Env;
use crate::context::Context;

/// A recorded launch.
pub trait Kernel: std::fmt::Debug {
    /// Its label: once recorded, the recording's scope path and the op's
    /// own name ([`super::Graph::op`]).
    fn label(&self) -> &str;
    fn label_mut(&mut self) -> &mut String;
    /// Every buffer the launch binds.
    fn uses(&self) -> Vec<BufId>;
    /// The launch on the resolved tensors.
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>>;
}

/// The buffers a field of an op binds ([`Kernel::uses`]): a value its
/// buffer, a number none, a composite its parts in order.
pub trait Binds {
    fn binds(&self, _out: &mut Vec<BufId>) {}
}

impl Binds for Val {
    fn binds(&self, out: &mut Vec<BufId>) {
        out.push(self.id);
    }
}

impl Binds for usize {}
impl Binds for f32 {}

impl<T: Binds + ?Sized> Binds for &T {
    fn binds(&self, out: &mut Vec<BufId>) {
        (**self).binds(out);
    }
}

impl<T: Binds> Binds for Option<T> {
    fn binds(&self, out: &mut Vec<BufId>) {
        if let Some(v) = self {
            v.binds(out);
        }
    }
}

impl<T: Binds, const N: usize> Binds for [T; N] {
    fn binds(&self, out: &mut Vec<BufId>) {
        self.iter().for_each(|v| v.binds(out));
    }
}

impl<A: Binds, B: Binds> Binds for (A, B) {
    fn binds(&self, out: &mut Vec<BufId>) {
        self.0.binds(out);
        self.1.binds(out);
    }
}

impl<A: Binds, B: Binds, C: Binds> Binds for (A, B, C) {
    fn binds(&self, out: &mut Vec<BufId>) {
        self.0.binds(out);
        self.1.binds(out);
        self.2.binds(out);
    }
}

/// The [`Kernel`] methods every op has alike, inside its `impl Kernel`:
/// `label` and `label_mut` on its `label` field, `uses` from the listed
/// fields (each [`Binds`]), in order.
macro_rules! binds {
    ($($field:ident),* $(,)?) => {
        fn label(&self) -> &str {
            &self.label
        }
        fn label_mut(&mut self) -> &mut String {
            &mut self.label
        }
        fn uses(&self) -> Vec<$crate::graph::BufId> {
            let mut v = Vec::new();
            $($crate::graph::kernel::Binds::binds(&self.$field, &mut v);)*
            v
        }
    };
}
pub(crate) use binds;

/// The prologue's check of what an op's builders must set: the name of the
/// first `(unset, name)` that is unset, as `{kernel} `{label}`: {name} not set`.
pub fn require(kernel: &str, label: &str, args: &[(bool, &str)]) -> Result<()> {
    match args.iter().find(|(unset, _)| *unset) {
        Some((_, name)) => Err(unset(kernel, label, name)),
        None => Ok(()),
    }
}

/// The error of an argument `name` the builders did not set.
pub fn unset(kernel: &str, label: &str, name: &str) -> Error {
    Error::Internal(format!("{kernel} `{label}`: {name} not set"))
}
