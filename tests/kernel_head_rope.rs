//! Per-head q/k RMS norm + rotate-half RoPE on the adapter against the f64
//! CPU reference: heads 1..16, head_dim 8, 16, 24 (an odd multiple of 8), 64,
//! 128 and 256 (the largest), odd row counts, norm only / rope only / both, f32/f16/bf16 norm
//! weights, every thread layout, on the Q and K blocks of a fused qkv buffer
//! (ld > width, a column offset, rows through dense and grouped maps with a
//! first-row offset). The whole buffer is compared, so a write outside the
//! block's rows and columns shows up. Also the graph op, and bad arguments.

mod common;

use common::expect_err;

use ewam::graph::ops_vl::HeadNormRope;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::head_rope::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::tensor::quantize;
use ewam::Context;

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::BF16];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Norm,
    Rope,
    Both,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    m: usize,
    heads: usize,
    head_dim: usize,
    dt: Dtype,
    mode: Mode,
    /// Which block of a fused [q | k | v] row: 0 = Q, 1 = K.
    block: usize,
    /// Rows through a grouped map with a first-row offset, else dense.
    grouped: bool,
    /// Threads per head (None: the adapter's choice).
    threads: Option<u32>,
}

/// Host data of one case: the fused buffer, the weight, the table, the map.
struct Data {
    buf: Vec<f32>,
    w: Vec<f32>,
    table: Vec<f32>,
    rows: RowMap,
    start: usize,
}

fn data(rng: &mut SplitMix64, c: &Case) -> Data {
    let width = c.heads * c.head_dim;
    // Fused rows [q (heads) | k (heads) | v (heads)] plus 3 spare columns.
    let ld = 3 * width + 3;
    // Grouped: groups of 5 rows out of every 7, from physical row 2.
    let rows = if c.grouped {
        RowMap::grouped(ld, 5, 7, 2)
    } else {
        RowMap::dense(ld)
    };
    let total_rows = rows.phys(c.m - 1) + 2;
    let mut buf = common::rand(rng, total_rows * ld);
    // Some rows far from unit scale: the norm must not care.
    for (r, row) in buf.chunks_mut(ld).enumerate() {
        let f = [1.0, 7.5, 0.03][r % 3];
        row.iter_mut().for_each(|x| *x *= f);
    }
    let w = quantize(&common::rand(rng, c.head_dim), c.dt);
    // Qwen3-VL-like positions (large ones included) at the text theta.
    let positions: Vec<u32> = (0..c.m).map(|_| rng.below(40_000) as u32).collect();
    let table = rope_half_table(&positions, c.head_dim, 5_000_000.0);
    Data {
        buf,
        w,
        table,
        rows,
        start: c.block * width,
    }
}

/// Run one case; returns the worst absolute error.
fn check(ctx: &Context, seed: u64, c: Case) -> f32 {
    let mut rng = SplitMix64::new(seed);
    let d = data(&mut rng, &c);
    let bt = ctx.upload_f32("qkv", &[d.buf.len()], &d.buf).unwrap();
    let xt = bt.slice(d.start, &[d.buf.len() - d.start], "q").unwrap();
    let wt = ctx.upload("q_norm", &[c.head_dim], c.dt, &d.w).unwrap();
    let tt = ctx
        .upload_f32("rope", &[c.m, c.head_dim / 2, 2], &d.table)
        .unwrap();
    let norm = (c.mode != Mode::Rope).then_some((&wt, 1e-6f32));
    let table = (c.mode != Mode::Norm).then_some(&tt);
    let a = HeadNormRopeArgs {
        label: "test",
        x: &xt,
        rows: d.rows,
        m: c.m,
        heads: c.heads,
        head_dim: c.head_dim,
        norm,
        table,
        threads: c.threads,
    };
    let disp = head_norm_rope_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?}: {e}"));
    ctx.run("head_rope test", &[disp]).unwrap();
    let got = ctx.download(&bt).unwrap();

    let mut want = d.buf.clone();
    head_norm_rope_cpu(
        &mut want[d.start..],
        d.rows,
        c.m,
        c.heads,
        c.head_dim,
        (c.mode != Mode::Rope).then_some((&d.w[..], 1e-6)),
        (c.mode != Mode::Norm).then_some(&d.table[..]),
    );
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "{c:?}: {r}");
    r.worst_abs
}

#[test]
fn head_norm_rope_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 300;
    let (mut worst, mut count) = (0.0f32, 0);
    let threads = [
        None,
        Some(THREAD_CHOICES[0]),
        Some(THREAD_CHOICES[1]),
        Some(THREAD_CHOICES[2]),
        Some(THREAD_CHOICES[3]),
    ];
    for (i, &head_dim) in [8, 16, 24, 64, 128, 256].iter().enumerate() {
        for (j, &heads) in [1, 2, 3, 5, 8, 12, 16].iter().enumerate() {
            for (k, &mode) in [Mode::Norm, Mode::Rope, Mode::Both].iter().enumerate() {
                let s = i + j + k;
                let c = Case {
                    // Row counts that are multiples of nothing.
                    m: [1, 7, 37, 13][s % 4],
                    heads,
                    head_dim,
                    dt: DTYPES[s % 3],
                    mode,
                    block: (j + k) % 2,
                    grouped: s % 2 == 1,
                    threads: threads[(i + 2 * j + k) % 5],
                };
                seed += 1;
                worst = worst.max(check(ctx, seed, c));
                count += 1;
            }
        }
    }
    eprintln!("head_norm_rope: {count} cases pass, worst abs error {worst:.2e}");
}

/// Qwen3-VL-2B's text attention: 16 Q heads and 8 K heads of 128, both
/// blocks of one fused row, every weight dtype, the adapter's layout and the
/// GPU layout (32 threads per head).
#[test]
fn head_norm_rope_qwen3vl_shapes() {
    let Some(ctx) = common::ctx() else { return };
    let mut worst = 0.0f32;
    for (i, (heads, block)) in [(16, 0), (8, 1)].into_iter().enumerate() {
        for (j, threads) in [None, Some(TPH_GPU_MAX)].into_iter().enumerate() {
            let c = Case {
                m: 61,
                heads,
                head_dim: 128,
                dt: DTYPES[(i + j) % 3],
                mode: Mode::Both,
                block,
                grouped: false,
                threads,
            };
            worst = worst.max(check(ctx, 700 + (2 * i + j) as u64, c));
        }
    }
    eprintln!("head_norm_rope 16/8 x 128: worst abs error {worst:.2e}");
}

/// The graph op resolves to the same launch: q and k blocks of a fused
/// buffer, norm and rope, through `Graph` and `resolve`.
#[test]
fn head_norm_rope_graph_op() {
    let Some(ctx) = common::ctx() else { return };
    let (m, heads, hd) = (9, 4, 16);
    let ld = 3 * heads * hd;
    let mut rng = SplitMix64::new(42);
    let buf = common::rand(&mut rng, m * ld);
    let w = common::rand(&mut rng, hd);
    let positions: Vec<u32> = (0..m as u32).collect();
    let table = rope_half_table(&positions, hd, 10000.0);

    let mut g = Graph::new();
    let qkv = g.constant_f32("qkv", &[m, ld], buf.clone());
    let wv = g.constant_f32("q_norm", &[hd], w.clone());
    let tv = g.constant_f32("rope", &[m, hd / 2, 2], table.clone());
    for col in [0, heads * hd] {
        g.op(HeadNormRope::new("vl.q_norm", &qkv.cols(col).unwrap())
            .rows(m)
            .x_rows(RowMap::dense(ld))
            .heads(heads, hd)
            .norm(&wv, 1e-6)
            .table(&tv));
    }
    let layout = Layout {
        lists: vec![("all", vec!["main"])],
    };
    let res = resolve(ctx, &g, &layout, "head_rope graph").unwrap();
    ctx.run("head_rope graph", &res.lists[0]).unwrap();
    let got = ctx.download(&res.env.t(&qkv).unwrap()).unwrap();

    let mut want = buf;
    for col in [0, heads * hd] {
        let n = Some((&w[..], 1e-6));
        head_norm_rope_cpu(
            &mut want[col..],
            RowMap::dense(ld),
            m,
            heads,
            hd,
            n,
            Some(&table),
        );
    }
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "graph op: {r}");
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn head_norm_rope_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[4, 64], Dtype::F32).unwrap();
    let w = ctx.zeros("w", &[32], Dtype::BF16).unwrap();
    let w_long = ctx.zeros("wl", &[64], Dtype::F32).unwrap();
    let table = ctx.zeros("t", &[4, 16, 2], Dtype::F32).unwrap();
    let table_short = ctx.zeros("ts", &[3, 16, 2], Dtype::F32).unwrap();
    let base = HeadNormRopeArgs {
        label: "bad",
        x: &x,
        rows: RowMap::dense(64),
        m: 4,
        heads: 2,
        head_dim: 32,
        norm: Some((&w, 1e-6)),
        table: Some(&table),
        threads: None,
    };
    assert!(head_norm_rope_gpu(ctx, &base).is_ok());
    let mut a = base;
    a.head_dim = 31;
    a.heads = 1;
    expect_err(
        head_norm_rope_gpu(ctx, &a),
        &["head_norm_rope `bad`", "`head_dim`"],
    );
    let mut a = base;
    a.norm = None;
    a.table = None;
    expect_err(head_norm_rope_gpu(ctx, &a), &["`norm`", "nothing to do"]);
    let mut a = base;
    a.norm = Some((&w_long, 1e-6));
    expect_err(head_norm_rope_gpu(ctx, &a), &["`norm.weight`", "[32]"]);
    let mut a = base;
    a.norm = Some((&w, -1.0));
    expect_err(head_norm_rope_gpu(ctx, &a), &["`norm.eps`"]);
    let mut a = base;
    a.table = Some(&table_short);
    expect_err(head_norm_rope_gpu(ctx, &a), &["`table`", "[m >= 4, 16, 2]"]);
    let mut a = base;
    a.m = 5;
    a.table = None;
    expect_err(head_norm_rope_gpu(ctx, &a), &["`x`", "at least 320"]);
    let mut a = base;
    a.threads = Some(12);
    expect_err(head_norm_rope_gpu(ctx, &a), &["`threads`", "power of two"]);
    // The weight living in the buffer being rewritten is a usage conflict.
    let wx = x.slice(0, &[32], "w_in_x").unwrap();
    let mut a = base;
    a.norm = Some((&wx, 1e-6));
    expect_err(
        head_norm_rope_gpu(ctx, &a),
        &["`norm.weight`", "shares a buffer"],
    );
}
