//! Typed launch descriptions with builder-style arguments: what a model's
//! forward records. Each names its buffers as [`Val`]s (so the recorder
//! knows what it touches) and, at resolution, becomes the kernel crate's
//! launch on the real tensors.
//!
//! ```ignore
//! g.op(Gemm::new("video.blocks.0.ffn.0", &h, &w.ffn_in.weight, &ffn).rows(m).bias(&b).act(Gelu));
//! ```

use ewam_kernels::attention::{attention_gpu, AttentionArgs, TelemetryOut};
use ewam_kernels::check::{check_finite_gpu, CheckArgs, CheckMode};
use ewam_kernels::elementwise::{
    axpby_gpu, copy_rows_gpu, silu_gpu, AxpbyArgs, CopyRowsArgs, SiluArgs,
};
use ewam_kernels::embed::{timestep_embedding_gpu, TimestepEmbeddingArgs};
use ewam_kernels::gemm::{gemm_gpu, Activation, GemmArgs, LnPrologue, Output};
use ewam_kernels::norm::{
    layernorm_affine_gpu, layernorm_mod_gpu, rmsnorm_gpu, Modulation as ModArgs, NormArgs,
};
use ewam_kernels::patch::{
    patchify_gpu, unpatchify_gpu, PatchGeometry, PatchifyArgs, UnpatchifyArgs,
};
use ewam_kernels::reduce::{mean_rows_gpu, MeanRowsArgs};
use ewam_kernels::rope::{qk_norm_rope_gpu, QkNormRopeArgs, QkSecond, Rope as RopeArgs};
use ewam_kernels::RowMap;
use ewam_kernels::{Dispatch, Result, Tensor};

use super::kernel::{binds, require, Binds, Kernel};
use super::recorder::{BufId, Val};
use super::resolve::Env;
use crate::context::Context;

/// The per-row gate of a gated-residual GEMM: `y += (weight[off..] +
/// table[slots[row]][table_offset..]) * v`.
#[derive(Debug, Clone)]
pub struct Gate {
    pub weight: Option<(Val, usize)>,
    pub table: Val,
    pub table_offset: usize,
    pub table_ld: usize,
    pub slots: Val,
}

impl Binds for Gate {
    fn binds(&self, out: &mut Vec<BufId>) {
        (&self.weight, &self.table, &self.slots).binds(out);
    }
}

impl Gate {
    /// Its weight, table and slots after resolution.
    fn tensors(&self, env: &Env) -> Result<(Option<Tensor>, [Tensor; 2])> {
        let weight = env.opt(self.weight.as_ref().map(|w| &w.0))?;
        Ok((weight, env.ts([&self.table, &self.slots])?))
    }

    /// The kernel's gate on those tensors.
    fn args<'a>(
        &self,
        (weight, [table, slots]): &'a (Option<Tensor>, [Tensor; 2]),
    ) -> ewam_kernels::gemm::Gate<'a> {
        ewam_kernels::gemm::Gate {
            weight: weight.as_ref().zip(self.weight.as_ref().map(|w| w.1)),
            table,
            table_offset: self.table_offset,
            table_ld: self.table_ld,
            slots,
        }
    }
}

/// A model's typed projection `x W^T (+ b)`, for [`linear`].
pub trait Projection {
    fn weight(&self) -> &Val;
    fn bias(&self) -> Option<&Val>;
}

/// `y = x W^T + b` of projection `w` over `m` rows of `x` (the output mode
/// and row maps set with the builders).
pub fn linear(label: &str, x: &Val, w: &impl Projection, y: &Val, m: usize) -> Gemm {
    Gemm::new(label, x, w.weight(), y).bias(w.bias()).rows(m)
}

/// `y (op)= act(x W^T + b)` ([`gemm_gpu`]).
#[derive(Debug, Clone)]
pub struct Gemm {
    label: String,
    x: Val,
    x_rows: RowMap,
    w: Val,
    bias: Option<Val>,
    y: Val,
    y_rows: RowMap,
    m: usize,
    act: Activation,
    out: Output,
    gate: Option<Gate>,
    /// The modulated LayerNorm applied to x while it is staged (matrix
    /// units): `x` is then the raw rows.
    ln: Option<(Modulation, f32)>,
}

impl Gemm {
    /// Dense `y = x W^T` over the rows set by [`Gemm::rows`].
    pub fn new(label: &str, x: &Val, w: &Val, y: &Val) -> Gemm {
        let (n, k) = (w.dim_from_end(1), w.dim_from_end(0));
        Gemm {
            label: label.into(),
            x: x.clone(),
            x_rows: RowMap::dense(k),
            w: w.clone(),
            bias: None,
            y: y.clone(),
            y_rows: RowMap::dense(n),
            m: 0,
            act: Activation::None,
            out: Output::Store,
            gate: None,
            ln: None,
        }
    }
    /// Multiply `LN(x)(1 + scale) + shift` (the modulation `md`, eps `eps`)
    /// instead of x: the norm applied while the matrix-unit kernel stages
    /// x, no launch and no buffer of its own ([`ewam_kernels::gemm::LnPrologue`]).
    pub fn ln(mut self, md: Modulation, eps: f32) -> Self {
        self.ln = Some((md, eps));
        self
    }
    /// Logical rows.
    pub fn rows(mut self, m: usize) -> Self {
        self.m = m;
        self
    }
    pub fn bias(mut self, b: Option<&Val>) -> Self {
        self.bias = b.cloned();
        self
    }
    pub fn x_rows(mut self, r: RowMap) -> Self {
        self.x_rows = r;
        self
    }
    pub fn y_rows(mut self, r: RowMap) -> Self {
        self.y_rows = r;
        self
    }
    pub fn act(mut self, a: Activation) -> Self {
        self.act = a;
        self
    }
    /// `y += v`.
    pub fn residual(mut self) -> Self {
        self.out = Output::Residual;
        self
    }
    /// `y += gate * v`.
    pub fn gated(mut self, g: Gate) -> Self {
        self.out = Output::Gated;
        self.gate = Some(g);
        self
    }
}

impl Kernel for Gemm {
    binds!(x, w, bias, y, gate, ln);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        require("gemm", &self.label, &[(self.m == 0, "rows")])?;
        let [x, w, y] = env.ts([&self.x, &self.w, &self.y])?;
        let bias = env.opt(self.bias.as_ref())?;
        let gate = self.gate.as_ref().map(|g| g.tensors(env)).transpose()?;
        let ln = self.ln.as_ref().map(|l| l.0.tensors(env)).transpose()?;
        let mut a = GemmArgs::new(&self.label, &x, &w, &y, self.m);
        a.ln = self
            .ln
            .as_ref()
            .zip(ln.as_ref())
            .map(|((md, eps), t)| LnPrologue {
                modulation: md.args(t),
                eps: *eps,
            });
        a.x_rows = self.x_rows;
        a.y_rows = self.y_rows;
        a.bias = bias.as_ref();
        a.act = self.act;
        a.out = self.out;
        a.gate = self
            .gate
            .as_ref()
            .zip(gate.as_ref())
            .map(|(g, t)| g.args(t));
        gemm_gpu(ctx, &a)
    }
}

/// The affine part of a row norm.
#[derive(Debug, Clone)]
pub enum NormKind {
    /// `LN(x)(1 + scale) + shift` with a block's or head's modulation.
    Modulated(Modulation),
    /// `LN(x) w + b`.
    Affine { weight: Val, bias: Val },
    /// `RMS(x) w`.
    Rms { weight: Val },
}

impl Binds for NormKind {
    fn binds(&self, out: &mut Vec<BufId>) {
        match self {
            NormKind::Modulated(m) => m.binds(out),
            NormKind::Affine { weight, bias } => (weight, bias).binds(out),
            NormKind::Rms { weight } => weight.binds(out),
        }
    }
}

/// A modulation table read per row (see [`ewam_kernels::norm::Modulation`]).
#[derive(Debug, Clone)]
pub struct Modulation {
    pub weight: Val,
    pub weight_scale: usize,
    pub weight_shift: usize,
    pub table: Val,
    pub table_ld: usize,
    pub table_scale: usize,
    pub table_shift: usize,
    pub slots: Val,
}

impl Binds for Modulation {
    fn binds(&self, out: &mut Vec<BufId>) {
        (&self.weight, &self.table, &self.slots).binds(out);
    }
}

impl Modulation {
    /// Its weight, table and slots after resolution.
    fn tensors(&self, env: &Env) -> Result<[Tensor; 3]> {
        env.ts([&self.weight, &self.table, &self.slots])
    }

    /// The kernel's modulation on those tensors.
    fn args<'a>(&self, [weight, table, slots]: &'a [Tensor; 3]) -> ModArgs<'a> {
        ModArgs {
            weight,
            weight_scale: self.weight_scale,
            weight_shift: self.weight_shift,
            table,
            table_ld: self.table_ld,
            table_scale: self.table_scale,
            table_shift: self.table_shift,
            slots,
        }
    }

    /// A block's: `modulation [1, 6, dim] + e0[slot]`, shift chunk `shift`
    /// and scale chunk `shift + 1`.
    pub fn block(weight: &Val, e0: &Val, slots: &Val, dim: usize, shift: usize) -> Modulation {
        Modulation {
            weight: weight.clone(),
            weight_scale: (shift + 1) * dim,
            weight_shift: shift * dim,
            table: e0.clone(),
            table_ld: 6 * dim,
            table_scale: (shift + 1) * dim,
            table_shift: shift * dim,
            slots: slots.clone(),
        }
    }
    /// A head's: `(shift, scale) = modulation [1, 2, dim] + e[slot]`.
    pub fn head(weight: &Val, e: &Val, slots: &Val, dim: usize) -> Modulation {
        Modulation {
            weight: weight.clone(),
            weight_scale: dim,
            weight_shift: 0,
            table: e.clone(),
            table_ld: dim,
            table_scale: 0,
            table_shift: 0,
            slots: slots.clone(),
        }
    }
}

/// A row norm `y = norm(x)` over `n` columns of `m` rows.
#[derive(Debug, Clone)]
pub struct Norm {
    label: String,
    x: Val,
    x_rows: RowMap,
    y: Val,
    m: usize,
    n: usize,
    eps: f32,
    kind: NormKind,
}

impl Norm {
    fn new(label: &str, x: &Val, y: &Val, kind: NormKind) -> Norm {
        let n = x.dim_from_end(0);
        Norm {
            label: label.into(),
            x: x.clone(),
            x_rows: RowMap::dense(n),
            y: y.clone(),
            m: 0,
            n,
            eps: 0.0,
            kind,
        }
    }
    /// Modulated LayerNorm.
    pub fn modulated(label: &str, x: &Val, y: &Val, m: Modulation) -> Norm {
        Norm::new(label, x, y, NormKind::Modulated(m))
    }
    /// LayerNorm with weight and bias.
    pub fn affine(label: &str, x: &Val, y: &Val, weight: &Val, bias: &Val) -> Norm {
        let kind = NormKind::Affine {
            weight: weight.clone(),
            bias: bias.clone(),
        };
        Norm::new(label, x, y, kind)
    }
    /// RMSNorm with weight.
    pub fn rms(label: &str, x: &Val, y: &Val, weight: &Val) -> Norm {
        Norm::new(
            label,
            x,
            y,
            NormKind::Rms {
                weight: weight.clone(),
            },
        )
    }
    /// `m` rows (of `x`'s last dimension; dense unless [`Norm::x_rows`]).
    pub fn rows(mut self, m: usize) -> Self {
        self.m = m;
        self
    }
    pub fn x_rows(mut self, r: RowMap) -> Self {
        self.x_rows = r;
        self
    }
    pub fn eps(mut self, eps: f32) -> Self {
        self.eps = eps;
        self
    }
}

impl Kernel for Norm {
    binds!(x, y, kind);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, y] = env.ts([&self.x, &self.y])?;
        let mut a = NormArgs::new(&self.label, &x, &y, self.m, self.n, self.eps);
        a.x_rows = self.x_rows;
        let d = match &self.kind {
            NormKind::Modulated(m) => layernorm_mod_gpu(ctx, &a, &m.args(&m.tensors(env)?))?,
            NormKind::Affine { weight, bias } => {
                let [w, b] = env.ts([weight, bias])?;
                layernorm_affine_gpu(ctx, &a, &w, &b)?
            }
            NormKind::Rms { weight } => rmsnorm_gpu(ctx, &a, &env.t(weight)?)?,
        };
        Ok(vec![d])
    }
}

/// RoPE of a q/k norm: a `(cos, sin)` table read at `pos_offset + r % tokens_per_sample`.
#[derive(Debug, Clone)]
pub struct RopeTable {
    pub table: Val,
    pub pos_offset: usize,
    pub tokens_per_sample: usize,
}

impl Binds for RopeTable {
    fn binds(&self, out: &mut Vec<BufId>) {
        self.table.binds(out);
    }
}

/// Per-head RMS norm over the full width, then RoPE, in place on `m` rows of `x`.
#[derive(Debug, Clone)]
pub struct QkNorm {
    label: String,
    x: Val,
    rows: RowMap,
    m: usize,
    heads: usize,
    head_dim: usize,
    weight: Val,
    eps: f32,
    rope: Option<RopeTable>,
    /// The K block of the same rows, in the same launch: (view, weight).
    second: Option<(Val, Val)>,
}

impl QkNorm {
    pub fn new(label: &str, x: &Val, weight: &Val, heads: usize, head_dim: usize) -> QkNorm {
        QkNorm {
            label: label.into(),
            x: x.clone(),
            rows: RowMap::dense(heads * head_dim),
            m: 0,
            heads,
            head_dim,
            weight: weight.clone(),
            eps: 0.0,
            rope: None,
            second: None,
        }
    }
    /// Also normalise `x` (a view of the same buffer, same rows: the K block
    /// of fused Q/K/V rows) with `weight`, in the same launch.
    pub fn second(mut self, x: &Val, weight: &Val) -> Self {
        self.second = Some((x.clone(), weight.clone()));
        self
    }
    /// `m` rows laid out by `r`.
    pub fn rows(mut self, m: usize, r: RowMap) -> Self {
        self.m = m;
        self.rows = r;
        self
    }
    pub fn eps(mut self, eps: f32) -> Self {
        self.eps = eps;
        self
    }
    pub fn rope(mut self, rope: Option<&RopeTable>) -> Self {
        self.rope = rope.cloned();
        self
    }
}

impl Kernel for QkNorm {
    binds!(x, weight, rope, second);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, weight] = env.ts([&self.x, &self.weight])?;
        let second = self
            .second
            .as_ref()
            .map(|(k, w)| env.ts([k, w]))
            .transpose()?;
        let table = env.opt(self.rope.as_ref().map(|r| &r.table))?;
        let rope = match (&self.rope, &table) {
            (Some(r), Some(table)) => RopeArgs::Table {
                table,
                pos_offset: r.pos_offset,
                tokens_per_sample: r.tokens_per_sample,
            },
            _ => RopeArgs::None,
        };
        let a = QkNormRopeArgs {
            label: &self.label,
            x: &x,
            rows: self.rows,
            m: self.m,
            heads: self.heads,
            head_dim: self.head_dim,
            weight: &weight,
            eps: self.eps,
            rope,
            threads: None,
            second: second.as_ref().map(|[x, weight]| QkSecond { x, weight }),
        };
        Ok(vec![qk_norm_rope_gpu(ctx, &a)?])
    }
}

/// Telemetry output of an attention launch: per-step stride and base.
#[derive(Debug, Clone)]
pub struct Telemetry {
    pub buffer: Val,
    pub base: usize,
    pub step_stride: usize,
}

impl Binds for Telemetry {
    fn binds(&self, out: &mut Vec<BufId>) {
        self.buffer.binds(out);
    }
}

/// Segmented flash attention over tile lists ([`attention_gpu`]): query and
/// key/value rows come from the five input bindings, as the tile lists say.
#[derive(Debug, Clone)]
pub struct Attention {
    pub label: String,
    pub heads: usize,
    pub head_dim: usize,
    pub inputs: [Option<Val>; 5],
    pub out: Val,
    pub qtiles: Val,
    pub ktiles: Val,
    pub n_qtiles: usize,
    pub telemetry: Option<Telemetry>,
    /// The current step index (telemetry rows per step).
    pub step: Option<Val>,
    /// The action query tiles see far more keys than the others (split-KV
    /// where the kernel benefits; [`AttentionArgs::split_steered`]).
    pub split_action: bool,
}

/// Tile lists of one attention family (query tiles, key tiles, capacity).
#[derive(Debug, Clone)]
pub struct Tiles {
    pub qt: Val,
    pub kt: Val,
    pub q_cap: usize,
    pub k_cap: usize,
}

impl Attention {
    pub fn new(label: &str, heads: usize, head_dim: usize, out: &Val, tiles: &Tiles) -> Attention {
        Attention {
            label: label.into(),
            heads,
            head_dim,
            inputs: Default::default(),
            out: out.clone(),
            qtiles: tiles.qt.clone(),
            ktiles: tiles.kt.clone(),
            n_qtiles: tiles.q_cap,
            telemetry: None,
            step: None,
            split_action: false,
        }
    }
    /// Let the action query tiles split their key lists (split-KV).
    pub fn split_action(mut self) -> Self {
        self.split_action = true;
        self
    }
    /// Bind `v` as input `i`.
    pub fn input(mut self, i: usize, v: Option<&Val>) -> Self {
        self.inputs[i] = v.cloned();
        self
    }
    pub fn telemetry(mut self, t: Telemetry, step: &Val) -> Self {
        self.telemetry = Some(t);
        self.step = Some(step.clone());
        self
    }
}

/// The resolved tensors of an [`Attention`], to rebuild its launch per call.
#[derive(Clone)]
pub struct AttentionTensors {
    pub inputs: [Option<Tensor>; 5],
    pub out: Tensor,
    pub qtiles: Tensor,
    pub ktiles: Tensor,
    pub telemetry: Option<Tensor>,
    pub step: Option<Tensor>,
}

impl Attention {
    /// Its tensors after resolution.
    pub fn tensors(&self, env: &Env) -> Result<AttentionTensors> {
        let mut inputs: [Option<Tensor>; 5] = Default::default();
        for (t, v) in inputs.iter_mut().zip(&self.inputs) {
            *t = env.opt(v.as_ref())?;
        }
        let [out, qtiles, ktiles] = env.ts([&self.out, &self.qtiles, &self.ktiles])?;
        Ok(AttentionTensors {
            inputs,
            out,
            qtiles,
            ktiles,
            telemetry: env.opt(self.telemetry.as_ref().map(|t| &t.buffer))?,
            step: env.opt(self.step.as_ref())?,
        })
    }

    /// The kernel arguments on resolved tensors `t`.
    pub fn args<'a>(&'a self, t: &'a AttentionTensors) -> AttentionArgs<'a> {
        let inputs = [0, 1, 2, 3, 4].map(|i| t.inputs[i].as_ref());
        let mut a = AttentionArgs::new(
            &self.label,
            self.heads,
            self.head_dim,
            inputs,
            &t.out,
            &t.qtiles,
            &t.ktiles,
            self.n_qtiles,
        );
        if let (Some(tel), Some(buffer)) = (&self.telemetry, &t.telemetry) {
            a.telemetry = Some(TelemetryOut {
                buffer,
                base: tel.base,
                step_stride: tel.step_stride,
            });
        }
        a.step = t.step.as_ref();
        a.split_steered = self.split_action;
        a
    }
}

impl Kernel for Attention {
    binds!(inputs, out, qtiles, ktiles, telemetry, step);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let t = self.tensors(env)?;
        attention_gpu(ctx, &self.args(&t))
    }
}

/// Copy `m` rows of `cols` columns between row maps.
#[derive(Debug, Clone)]
pub struct CopyRows {
    label: String,
    src: Val,
    src_rows: RowMap,
    dst: Val,
    dst_rows: RowMap,
    m: usize,
    cols: usize,
}

impl CopyRows {
    /// `m` dense rows of `cols` columns (set other layouts with the builders).
    pub fn new(label: &str, src: &Val, dst: &Val, m: usize, cols: usize) -> CopyRows {
        CopyRows {
            label: label.into(),
            src: src.clone(),
            src_rows: RowMap::dense(cols),
            dst: dst.clone(),
            dst_rows: RowMap::dense(cols),
            m,
            cols,
        }
    }
    pub fn src_rows(mut self, r: RowMap) -> Self {
        self.src_rows = r;
        self
    }
    pub fn dst_rows(mut self, r: RowMap) -> Self {
        self.dst_rows = r;
        self
    }
}

impl Kernel for CopyRows {
    binds!(src, dst);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [src, dst] = env.ts([&self.src, &self.dst])?;
        let a = CopyRowsArgs {
            label: &self.label,
            src: &src,
            src_rows: self.src_rows,
            dst: &dst,
            dst_rows: self.dst_rows,
            m: self.m,
            cols: self.cols,
        };
        Ok(vec![copy_rows_gpu(ctx, &a)?])
    }
}

/// `y = a x1 + b x2` over the first `n` elements.
#[derive(Debug, Clone)]
pub struct Axpby {
    label: String,
    a: f32,
    x1: Val,
    b: f32,
    x2: Val,
    y: Val,
    n: usize,
}

impl Axpby {
    /// `y = a x1 + b x2` over all of `y`.
    pub fn new(label: &str, a: f32, x1: &Val, b: f32, x2: &Val, y: &Val) -> Axpby {
        Axpby {
            label: label.into(),
            a,
            x1: x1.clone(),
            b,
            x2: x2.clone(),
            y: y.clone(),
            n: y.numel(),
        }
    }
    /// `y = x` (as `1 x + 0 x`) over all of `x`.
    pub fn copy(label: &str, x: &Val, y: &Val) -> Axpby {
        Axpby {
            n: x.numel(),
            ..Axpby::new(label, 1.0, x, 0.0, x, y)
        }
    }
}

impl Kernel for Axpby {
    binds!(x1, x2, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x1, x2, y] = env.ts([&self.x1, &self.x2, &self.y])?;
        let a = AxpbyArgs {
            label: &self.label,
            a: self.a,
            x1: &x1,
            x1_offset: 0,
            b: self.b,
            x2: &x2,
            x2_offset: 0,
            y: &y,
            y_offset: 0,
            n: self.n,
        };
        Ok(vec![axpby_gpu(ctx, &a)?])
    }
}

/// `y = SiLU(x)` over the first `n` elements.
#[derive(Debug, Clone)]
pub struct Silu {
    label: String,
    x: Val,
    y: Val,
    n: usize,
}

impl Silu {
    /// Over all of `x`.
    pub fn new(label: &str, x: &Val, y: &Val) -> Silu {
        Silu {
            label: label.into(),
            x: x.clone(),
            y: y.clone(),
            n: x.numel(),
        }
    }
}

impl Kernel for Silu {
    binds!(x, y);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, y] = env.ts([&self.x, &self.y])?;
        let a = SiluArgs {
            label: &self.label,
            x: &x,
            x_offset: 0,
            y: &y,
            y_offset: 0,
            n: self.n,
        };
        Ok(vec![silu_gpu(ctx, &a)?])
    }
}

/// Sinusoidal embedding of `m` timesteps (given as pieces) into `out`.
#[derive(Debug, Clone)]
pub struct TimeEmbed {
    label: String,
    times: Val,
    freqs: Val,
    out: Val,
    m: usize,
    freq_dim: usize,
}

impl TimeEmbed {
    /// Every row of `out [m, freq_dim]`.
    pub fn new(label: &str, times: &Val, freqs: &Val, out: &Val) -> TimeEmbed {
        TimeEmbed {
            label: label.into(),
            times: times.clone(),
            freqs: freqs.clone(),
            out: out.clone(),
            m: out.dim_from_end(1),
            freq_dim: out.dim_from_end(0),
        }
    }
}

impl Kernel for TimeEmbed {
    binds!(times, freqs, out);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [times, freqs, out] = env.ts([&self.times, &self.freqs, &self.out])?;
        let a = TimestepEmbeddingArgs {
            label: &self.label,
            times: &times,
            freqs: &freqs,
            out: &out,
            m: self.m,
            freq_dim: self.freq_dim,
        };
        Ok(vec![timestep_embedding_gpu(ctx, &a)?])
    }
}

/// Latent `[B, C, F, H, W]` to patch tokens, or back ([`Patch::unpatchify`]).
#[derive(Debug, Clone)]
pub struct Patch {
    label: String,
    latent: Val,
    geometry: PatchGeometry,
    tokens: Val,
    token_rows: RowMap,
    /// Tokens to latent instead.
    inverse: bool,
}

impl Patch {
    /// `tokens = patchify(latent)`, dense token rows.
    pub fn patchify(label: &str, latent: &Val, geometry: PatchGeometry, tokens: &Val) -> Patch {
        Patch {
            label: label.into(),
            latent: latent.clone(),
            geometry,
            tokens: tokens.clone(),
            token_rows: RowMap::dense(tokens.dim_from_end(0)),
            inverse: false,
        }
    }
    /// `latent = unpatchify(tokens)`, dense token rows.
    pub fn unpatchify(label: &str, tokens: &Val, geometry: PatchGeometry, latent: &Val) -> Patch {
        Patch {
            inverse: true,
            ..Patch::patchify(label, latent, geometry, tokens)
        }
    }
}

impl Kernel for Patch {
    binds!(latent, tokens);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [latent, tokens] = env.ts([&self.latent, &self.tokens])?;
        let (label, geometry, token_rows) = (self.label.as_str(), self.geometry, self.token_rows);
        let (latent, tokens) = (&latent, &tokens);
        let d = if self.inverse {
            let a = UnpatchifyArgs {
                label,
                tokens,
                token_rows,
                geometry,
                latent,
            };
            unpatchify_gpu(ctx, &a)?
        } else {
            let a = PatchifyArgs {
                label,
                latent,
                geometry,
                tokens,
                token_rows,
            };
            patchify_gpu(ctx, &a)?
        };
        Ok(vec![d])
    }
}

/// Mean of each group of `rows` rows: `out [groups, cols]`.
#[derive(Debug, Clone)]
pub struct MeanRows {
    label: String,
    x: Val,
    out: Val,
    groups: usize,
    rows: usize,
    cols: usize,
}

impl MeanRows {
    /// One group of `x`'s rows per row of `out`.
    pub fn new(label: &str, x: &Val, out: &Val) -> MeanRows {
        let groups = out.dim_from_end(1);
        MeanRows {
            label: label.into(),
            x: x.clone(),
            out: out.clone(),
            groups,
            rows: x.dim_from_end(1) / groups.max(1),
            cols: x.dim_from_end(0),
        }
    }
}

impl Kernel for MeanRows {
    binds!(x, out);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, out] = env.ts([&self.x, &self.out])?;
        let a = MeanRowsArgs {
            x: &x,
            x_rows: RowMap::dense(self.cols),
            out: &out,
            groups: self.groups,
            rows: self.rows,
            cols: self.cols,
        };
        Ok(vec![mean_rows_gpu(ctx, &a)?])
    }
}

/// How a [`CheckFinite`] writes its flag slots.
#[derive(Debug, Clone)]
pub enum CheckSlot {
    /// Add the count of non-finite elements of each group.
    Count,
    /// Lower each group's slot to `step[0] * step_mul + code` when it holds any.
    First { step: Val, step_mul: u32, code: u32 },
}

impl Binds for CheckSlot {
    fn binds(&self, out: &mut Vec<BufId>) {
        if let CheckSlot::First { step, .. } = self {
            step.binds(out);
        }
    }
}

/// A read-only non-finite check of `groups` groups of `n` consecutive
/// elements of `x` into `flags[0..groups]` ([`check_finite_gpu`]).
#[derive(Debug, Clone)]
pub struct CheckFinite {
    label: String,
    x: Val,
    groups: usize,
    n: usize,
    flags: Val,
    slot: CheckSlot,
}

impl CheckFinite {
    /// Count the non-finite elements of each group ([`CheckSlot::Count`]).
    pub fn new(label: &str, x: &Val, groups: usize, n: usize, flags: &Val) -> CheckFinite {
        CheckFinite {
            label: label.into(),
            x: x.clone(),
            groups,
            n,
            flags: flags.clone(),
            slot: CheckSlot::Count,
        }
    }
    /// Keep the first non-finite position instead ([`CheckSlot::First`]).
    pub fn first(mut self, step: &Val, step_mul: u32, code: u32) -> Self {
        self.slot = CheckSlot::First {
            step: step.clone(),
            step_mul,
            code,
        };
        self
    }
}

impl Kernel for CheckFinite {
    binds!(x, flags, slot);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let [x, flags] = env.ts([&self.x, &self.flags])?;
        let step = match &self.slot {
            CheckSlot::Count => None,
            CheckSlot::First { step, .. } => Some(env.t(step)?),
        };
        let mode = match (&self.slot, &step) {
            (CheckSlot::First { step_mul, code, .. }, Some(s)) => CheckMode::First {
                step: s,
                step_mul: *step_mul,
                code: *code,
            },
            _ => CheckMode::Count,
        };
        let a = CheckArgs {
            label: &self.label,
            x: &x,
            groups: self.groups,
            n: self.n,
            x_group_stride: self.n,
            flags: &flags,
            flags_offset: 0,
            mode,
        };
        Ok(vec![check_finite_gpu(ctx, &a)?])
    }
}
