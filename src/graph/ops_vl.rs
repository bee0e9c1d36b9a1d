//! Graph ops of the Qwen3-VL front end's attention: per-head q/k RMS norm
//! with rotate-half RoPE ([`HeadNormRope`], [`head_norm_rope_gpu`]) and
//! grouped-query attention with per-row key ranges ([`AttentionGqa`],
//! [`attention_gqa_gpu`]).
//!
//! ```ignore
//! g.op(HeadNormRope::new("vl.layers.3.q_norm", &qkv.cols(0)?).rows(n)
//!     .x_rows(RowMap::dense(4096)).heads(16, 128).norm(&w.q_norm, 1e-6).table(&rope));
//! g.op(AttentionGqa::new("vl.layers.3.attn", &qkv, &out).rows(n, n).heads(16, 8)
//!     .head_dim(128).cols(0, 2048, 3072).ld(4096).ranges(&ranges));
//! ```

use ewam_kernels::attention_gqa::{attention_gqa_gpu, Cols, GqaArgs};
use ewam_kernels::head_rope::{head_norm_rope_gpu, HeadNormRopeArgs};
use ewam_kernels::RowMap;
use ewam_kernels::{Dispatch, Result};

use super::kernel::{binds, require, unset, Kernel};
use super::recorder::Val;
use super::resolve::Env;
use crate::context::Context;

/// Per-head RMS norm (optional) then rotate-half RoPE (optional), in place
/// on `m` rows of `heads * head_dim` values of `x` (see
/// [`ewam_kernels::head_rope`]).
#[derive(Debug, Clone)]
pub struct HeadNormRope {
    label: String,
    x: Val,
    rows: Option<RowMap>,
    m: usize,
    heads: usize,
    head_dim: usize,
    norm: Option<(Val, f32)>,
    table: Option<Val>,
}

impl HeadNormRope {
    /// In place on `x` (typically `qkv.cols(col)`: the Q or K block of a
    /// fused row buffer); set rows, heads and at least one of norm / table.
    pub fn new(label: &str, x: &Val) -> HeadNormRope {
        HeadNormRope {
            label: label.into(),
            x: x.clone(),
            rows: None,
            m: 0,
            heads: 0,
            head_dim: 0,
            norm: None,
            table: None,
        }
    }
    /// Logical rows.
    pub fn rows(mut self, m: usize) -> Self {
        self.m = m;
        self
    }
    /// Row layout of `x` (default: dense rows of `heads * head_dim`).
    pub fn x_rows(mut self, r: RowMap) -> Self {
        self.rows = Some(r);
        self
    }
    pub fn heads(mut self, heads: usize, head_dim: usize) -> Self {
        self.heads = heads;
        self.head_dim = head_dim;
        self
    }
    /// RMS norm per head with `weight [head_dim]` (shared by the heads).
    pub fn norm(mut self, weight: &Val, eps: f32) -> Self {
        self.norm = Some((weight.clone(), eps));
        self
    }
    /// RoPE with an f32 `(cos, sin)` table `[m, head_dim / 2, 2]`.
    pub fn table(mut self, table: &Val) -> Self {
        self.table = Some(table.clone());
        self
    }
}

impl Kernel for HeadNormRope {
    binds!(x, norm, table);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let unset = [(self.m == 0, "rows"), (self.heads == 0, "heads")];
        require("head_norm_rope", &self.label, &unset)?;
        let x = env.t(&self.x)?;
        let weight = env.opt(self.norm.as_ref().map(|n| &n.0))?;
        let table = env.opt(self.table.as_ref())?;
        let a = HeadNormRopeArgs {
            label: &self.label,
            x: &x,
            rows: self
                .rows
                .unwrap_or_else(|| RowMap::dense(self.heads * self.head_dim)),
            m: self.m,
            heads: self.heads,
            head_dim: self.head_dim,
            norm: weight.as_ref().zip(self.norm.as_ref().map(|n| n.1)),
            table: table.as_ref(),
            threads: None,
        };
        Ok(vec![head_norm_rope_gpu(ctx, &a)?])
    }
}

/// Grouped-query attention with a key range per query row (see
/// [`ewam_kernels::attention_gqa`]): Q, K and V are column blocks of one
/// fused buffer by default ([`AttentionGqa::cols`], [`AttentionGqa::ld`]),
/// or K and V come from their own buffers ([`AttentionGqa::kv`]).
#[derive(Debug, Clone)]
pub struct AttentionGqa {
    label: String,
    q: Val,
    k: Val,
    v: Val,
    out: Val,
    q_rows: Option<RowMap>,
    kv_rows: Option<RowMap>,
    out_rows: Option<RowMap>,
    cols: Cols,
    m: usize,
    n_keys: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    ranges: Option<Val>,
    scale: Option<f32>,
}

impl AttentionGqa {
    /// Queries, keys and values from `qkv`, output into `out`; set rows,
    /// heads, head_dim, columns, ld and ranges.
    pub fn new(label: &str, qkv: &Val, out: &Val) -> AttentionGqa {
        AttentionGqa {
            label: label.into(),
            q: qkv.clone(),
            k: qkv.clone(),
            v: qkv.clone(),
            out: out.clone(),
            q_rows: None,
            kv_rows: None,
            out_rows: None,
            cols: Cols::default(),
            m: 0,
            n_keys: 0,
            heads: 0,
            kv_heads: 0,
            head_dim: 0,
            ranges: None,
            scale: None,
        }
    }
    /// `m` query rows over `n_keys` keys.
    pub fn rows(mut self, m: usize, n_keys: usize) -> Self {
        self.m = m;
        self.n_keys = n_keys;
        self
    }
    /// Query heads and K/V heads (`heads % kv_heads == 0`).
    pub fn heads(mut self, heads: usize, kv_heads: usize) -> Self {
        self.heads = heads;
        self.kv_heads = kv_heads;
        self
    }
    pub fn head_dim(mut self, d: usize) -> Self {
        self.head_dim = d;
        self
    }
    /// Element columns of Q, K and V head 0 in their rows.
    pub fn cols(mut self, q: usize, k: usize, v: usize) -> Self {
        self.cols = Cols {
            q,
            k,
            v,
            ..self.cols
        };
        self
    }
    pub fn q_cols(mut self, c: usize) -> Self {
        self.cols.q = c;
        self
    }
    pub fn k_cols(mut self, c: usize) -> Self {
        self.cols.k = c;
        self
    }
    pub fn v_cols(mut self, c: usize) -> Self {
        self.cols.v = c;
        self
    }
    /// Element column of head 0 in the output rows (default 0).
    pub fn out_cols(mut self, c: usize) -> Self {
        self.cols.out = c;
        self
    }
    /// Dense Q, K and V rows of `ld` elements (the fused buffer's width).
    pub fn ld(mut self, ld: usize) -> Self {
        self.q_rows = Some(RowMap::dense(ld));
        self.kv_rows = Some(RowMap::dense(ld));
        self
    }
    /// Row layout of Q.
    pub fn q_rows(mut self, r: RowMap) -> Self {
        self.q_rows = Some(r);
        self
    }
    /// Row layout of K and V.
    pub fn kv_rows(mut self, r: RowMap) -> Self {
        self.kv_rows = Some(r);
        self
    }
    /// Row layout of the output (default: dense rows of `heads * head_dim`).
    pub fn out_rows(mut self, r: RowMap) -> Self {
        self.out_rows = Some(r);
        self
    }
    /// K and V from their own buffers (e.g. caches) instead of `qkv`.
    pub fn kv(mut self, k: &Val, v: &Val) -> Self {
        self.k = k.clone();
        self.v = v.clone();
        self
    }
    /// u32 `[m, 2]` key range `(lo, hi)` of every query row.
    pub fn ranges(mut self, r: &Val) -> Self {
        self.ranges = Some(r.clone());
        self
    }
    /// Score scale (default `1 / sqrt(head_dim)`).
    pub fn scale(mut self, s: f32) -> Self {
        self.scale = Some(s);
        self
    }
}

impl Kernel for AttentionGqa {
    binds!(q, k, v, out, ranges);
    fn build(&self, ctx: &Context, env: &Env) -> Result<Vec<Dispatch>> {
        let unset_args = [
            (self.m == 0, "rows"),
            (self.heads == 0, "heads"),
            (self.head_dim == 0, "head_dim"),
        ];
        require("attention_gqa", &self.label, &unset_args)?;
        let ranges = self.ranges.as_ref();
        let ranges = ranges.ok_or_else(|| unset("attention_gqa", &self.label, "ranges"))?;
        let ranges = env.t(ranges)?;
        let [q, k, v, out] = env.ts([&self.q, &self.k, &self.v, &self.out])?;
        let qw = self.heads * self.head_dim;
        let kw = self.kv_heads * self.head_dim;
        let a = GqaArgs {
            label: &self.label,
            q: (&q, self.q_rows.unwrap_or_else(|| RowMap::dense(qw))),
            k: (&k, self.kv_rows.unwrap_or_else(|| RowMap::dense(kw))),
            v: (&v, self.kv_rows.unwrap_or_else(|| RowMap::dense(kw))),
            out: (&out, self.out_rows.unwrap_or_else(|| RowMap::dense(qw))),
            cols: self.cols,
            m: self.m,
            n_keys: self.n_keys,
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
            ranges: &ranges,
            scale: self
                .scale
                .unwrap_or_else(|| 1.0 / (self.head_dim as f32).sqrt()),
        };
        Ok(vec![attention_gqa_gpu(ctx, &a)?])
    }
}
