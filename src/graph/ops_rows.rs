//! Graph ops of the row kernels the VL front end needs: [`Gather`] (token
//! embeddings, bilinear position embeddings), [`Scatter`] (image features
//! into the token rows, DeepStack additions) and [`Swiglu`] (the gated MLP
//! activation). Builder style, like [`super::ops`]:
//!
//! ```ignore
//! g.op(Gather::new("vl.visual.pos_embed", &table, &idx, &x).rows(np).taps(4).weights(&w).add());
//! g.op(Scatter::new("vl.image_features", &image, &rows, &x).rows(ni));
//! g.op(Swiglu::new("vl.language_model.layers.0.mlp.act", &gate_up, &act).rows(n));
//! ```

use ewam_kernels::elementwise::{swiglu_gpu, SwigluArgs};
use ewam_kernels::gather::{gather_gpu, scatter_gpu, GatherArgs, Mode, ScatterArgs};
use ewam_kernels::{Dispatch, Result, RowMap};

use super::kernel::{binds, Kernel};
use super::recorder::Val;
use super::resolve::Env;
use crate::context::Context;

/// `y[r] (=|+=) sum_t w[r, t] table[idx[r, t]]` ([`gather_gpu`]): `table`
/// `[rows, n]` (f32, f16 or bf16; `n` its last dimension), `idx` u32
/// `[m, taps]`, optional f32 weights `[m, taps]`, y f32 rows through a row
/// map (dense `n` by default). Taps default to 1 and rows to
/// `idx.numel() / taps`; an index past the table contributes nothing.
#[derive(Debug, Clone)]
pub struct Gather {
    label: String,
    table: Val,
    idx: Val,
    weights: Option<Val>,
    y: Val,
    y_rows: RowMap,
    m: Option<usize>,
    taps: usize,
    mode: Mode,
}

impl Gather {
    /// One unweighted tap per row, stored into dense rows of `y`.
    pub fn new(label: &str, table: &Val, idx: &Val, y: &Val) -> Gather {
        Gather {
            label: label.into(),
            table: table.clone(),
            idx: idx.clone(),
            weights: None,
            y: y.clone(),
            y_rows: RowMap::dense(table.dim_from_end(0)),
            m: None,
            taps: 1,
            mode: Mode::Store,
        }
    }
    /// Logical output rows.
    pub fn rows(mut self, m: usize) -> Self {
        self.m = Some(m);
        self
    }
    /// Indices (and weights) per output row.
    pub fn taps(mut self, taps: usize) -> Self {
        self.taps = taps;
        self
    }
    /// Per-tap f32 weights `[m, taps]`.
    pub fn weights(mut self, w: &Val) -> Self {
        self.weights = Some(w.clone());
        self
    }
    pub fn y_rows(mut self, r: RowMap) -> Self {
        self.y_rows = r;
        self
    }
    /// `y += ...` instead of `y = ...`.
    pub fn add(mut self) -> Self {
        self.mode = Mode::Add;
        self
    }
}

impl Kernel for Gather {
    binds!(table, idx, weights, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [table, idx, y] = env.ts([&self.table, &self.idx, &self.y])?;
        let weights = env.opt(self.weights.as_ref())?;
        let m = self.m.unwrap_or(self.idx.numel() / self.taps.max(1));
        let mut a = GatherArgs::new(&self.label, &table, &idx, &y, m, self.taps);
        a.weights = weights.as_ref();
        a.y_rows = self.y_rows;
        a.mode = self.mode;
        gather_gpu(ctx, &a)
    }
}

/// `y[idx[r]] (=|+=) x[r]` ([`scatter_gpu`]): x f32 dense `[m, n]`, idx u32
/// `[m]` distinct destination rows, y f32 dense `[rows, n]`. `n` defaults
/// to x's last dimension and rows to `idx.numel()`; destinations past y's
/// rows are skipped.
#[derive(Debug, Clone)]
pub struct Scatter {
    label: String,
    x: Val,
    idx: Val,
    y: Val,
    m: Option<usize>,
    n: usize,
    mode: Mode,
}

impl Scatter {
    /// Store every row of `x` at its destination row of `y`.
    pub fn new(label: &str, x: &Val, idx: &Val, y: &Val) -> Scatter {
        Scatter {
            label: label.into(),
            x: x.clone(),
            idx: idx.clone(),
            y: y.clone(),
            m: None,
            n: x.dim_from_end(0),
            mode: Mode::Store,
        }
    }
    /// Rows of `x` scattered.
    pub fn rows(mut self, m: usize) -> Self {
        self.m = Some(m);
        self
    }
    /// Row width.
    pub fn cols(mut self, n: usize) -> Self {
        self.n = n;
        self
    }
    /// `y[idx[r]] += x[r]` instead of `=`.
    pub fn add(mut self) -> Self {
        self.mode = Mode::Add;
        self
    }
}

impl Kernel for Scatter {
    binds!(x, idx, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, idx, y] = env.ts([&self.x, &self.idx, &self.y])?;
        let a = ScatterArgs {
            label: &self.label,
            x: &x,
            idx: &idx,
            y: &y,
            m: self.m.unwrap_or(self.idx.numel()),
            n: self.n,
            mode: self.mode,
        };
        Ok(vec![scatter_gpu(ctx, &a)?])
    }
}

/// `y[r, c] = SiLU(x[r, c]) * x[r, n + c]` ([`swiglu_gpu`]): x f32 dense
/// `[m, 2n]` (gate columns, then up columns), y f32 dense `[m, n]`. `n`
/// defaults to y's last dimension and rows to `y.numel() / n`.
#[derive(Debug, Clone)]
pub struct Swiglu {
    label: String,
    x: Val,
    y: Val,
    m: Option<usize>,
    n: usize,
}

impl Swiglu {
    pub fn new(label: &str, x: &Val, y: &Val) -> Swiglu {
        Swiglu {
            label: label.into(),
            x: x.clone(),
            y: y.clone(),
            m: None,
            n: y.dim_from_end(0),
        }
    }
    /// Logical rows.
    pub fn rows(mut self, m: usize) -> Self {
        self.m = Some(m);
        self
    }
    /// Output row width `n` (x rows are `2n`).
    pub fn cols(mut self, n: usize) -> Self {
        self.n = n;
        self
    }
}

impl Kernel for Swiglu {
    binds!(x, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, y] = env.ts([&self.x, &self.y])?;
        let a = SwigluArgs {
            label: &self.label,
            x: &x,
            y: &y,
            m: self.m.unwrap_or(self.y.numel() / self.n.max(1)),
            n: self.n,
        };
        Ok(vec![swiglu_gpu(ctx, &a)?])
    }
}
