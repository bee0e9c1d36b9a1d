//! Row gather and row scatter on the adapter against `gather_cpu` /
//! `scatter_cpu`: taps 1 (token embeddings) and 4 (bilinear position
//! embeddings), weighted and unweighted, f32/f16/bf16 tables, Store and Add,
//! output row maps with offsets and groups, widths and row counts off the
//! workgroup size, out-of-range indices (skipped, never read), tables split
//! over several bindings (chunks starting mid-word in half precision), the
//! host checks, bad launches rejected by name, and the graph ops `Gather`,
//! `Scatter` and `Swiglu` recorded, resolved and run.

mod common;

use common::expect_err;

use ewam::graph::ops_rows::{Gather, Scatter, Swiglu};
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::elementwise::{swiglu_cpu, SWIGLU_TOLERANCE};
use ewam::kernels::gather::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap, Tolerance};
use ewam::tensor::quantize;
use ewam::Context;

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::BF16];

/// One gather: shapes, table dtype, weights, mode, output map, indices past
/// the table, and an optional cap on the table binding (forces splits).
#[derive(Clone, Copy, Debug)]
struct Case {
    m: usize,
    taps: usize,
    n: usize,
    rows: usize,
    dt: Dtype,
    weighted: bool,
    mode: Mode,
    /// y rows 2..2+5 of every 7-row block (ld = n + 3) instead of dense.
    grouped: bool,
    /// Set some indices to rows, rows + 5 and u32::MAX.
    out_of_range: bool,
    cap: Option<u64>,
}

impl Case {
    fn new(m: usize, taps: usize, n: usize, rows: usize, dt: Dtype) -> Case {
        Case {
            m,
            taps,
            n,
            rows,
            dt,
            weighted: false,
            mode: Mode::Store,
            grouped: false,
            out_of_range: false,
            cap: None,
        }
    }
}

/// Run one gather case, compare the whole output buffer (the rows the map
/// skips included) with the reference; returns the report line.
fn check_gather(ctx: &Context, seed: u64, c: Case) -> String {
    let mut rng = SplitMix64::new(seed);
    let (m, taps, n) = (c.m, c.taps, c.n);
    let table = quantize(&common::rand(&mut rng, c.rows * n), c.dt);
    let mut idx: Vec<u32> = (0..m * taps).map(|_| rng.below(c.rows) as u32).collect();
    if c.out_of_range {
        let bad = [c.rows as u32, c.rows as u32 + 5, u32::MAX];
        for (i, v) in idx.iter_mut().enumerate().filter(|(i, _)| i % 3 == 1) {
            *v = bad[i % bad.len()];
        }
    }
    let weights = common::rand(&mut rng, m * taps);
    let ymap = if c.grouped {
        RowMap::grouped(n + 3, 5, 7, 2)
    } else {
        RowMap::dense(n)
    };
    let y0 = common::rand(&mut rng, ymap.extent(m, n) + 4);

    let tt = ctx.upload("table", &[c.rows, n], c.dt, &table).unwrap();
    let it = ctx.upload_u32("idx", &[m, taps], &idx).unwrap();
    let wt = ctx.upload_f32("weights", &[m, taps], &weights).unwrap();
    let yt = ctx.upload_f32("y", &[y0.len()], &y0).unwrap();
    let mut a = GatherArgs::new("test", &tt, &it, &yt, m, taps);
    a.weights = c.weighted.then_some(&wt);
    a.y_rows = ymap;
    a.mode = c.mode;
    a.max_table_binding = c.cap;
    let d = gather_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?}: {e}"));
    if c.cap.is_some() {
        assert!(d.len() > 1, "expected a split table for {c:?}");
    }
    ctx.run("gather", &d).unwrap();
    let got = ctx.download(&yt).unwrap();

    let mut want = y0.clone();
    let w = c.weighted.then_some(&weights[..]);
    gather_cpu(&table, &idx, w, &mut want, ymap, m, taps, n, c.mode);
    let tol: Tolerance = if taps == 1 && !c.weighted {
        EXACT
    } else {
        TOLERANCE
    };
    let r = tol.compare(&got, &want);
    assert!(r.ok, "gather {c:?}: {r}");
    format!(
        "m={m} taps={taps} n={n} rows={} {} {:?}{}: {} dispatch(es), worst abs {:.2e} at index {} (row {}, col {})",
        c.rows,
        c.dt,
        c.mode,
        if c.weighted { " weighted" } else { "" },
        d.len(),
        r.worst_abs,
        r.worst_index,
        r.worst_index / ymap.ld,
        r.worst_index % ymap.ld
    )
}

/// Taps 1 and 4, weighted or not, every dtype, Store and Add, dense and
/// grouped outputs, over shapes around the workgroup size.
#[test]
fn gather_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    // (m, n, rows): 1, WG - 1, WG + 1 and large non-multiples.
    let shapes = [
        (1, 1, 1),
        (3, wg - 1, 7),
        (17, wg + 1, 301),
        (130, 1000, 50),
        (5, 2049, 3),
    ];
    let mut seed = 1;
    for (s, &(m, n, rows)) in shapes.iter().enumerate() {
        for taps in [1, 4] {
            for (d, dt) in DTYPES.into_iter().enumerate() {
                for (k, mode) in [Mode::Store, Mode::Add].into_iter().enumerate() {
                    let mut c = Case::new(m, taps, n, rows, dt);
                    c.mode = mode;
                    c.weighted = (s + d + k + taps) % 2 == 1;
                    c.grouped = (s + d + k) % 2 == 0;
                    seed += 1;
                    let line = check_gather(ctx, seed, c);
                    if k == 1 && d == 2 {
                        eprintln!("gather {line}");
                    }
                }
            }
        }
    }
}

/// The two Qwen3-VL uses exactly: an unweighted single-tap Store (token
/// embeddings, exact) and a weighted 4-tap Add (bilinear position
/// embeddings onto the patch embeddings), in bf16.
#[test]
fn gather_embedding_and_bilinear_forms() {
    let Some(ctx) = common::ctx() else { return };
    let embed = Case::new(37, 1, 96, 1000, Dtype::BF16);
    eprintln!("embedding: {}", check_gather(ctx, 71, embed));
    let mut pos = Case::new(64, 4, 72, 36, Dtype::BF16);
    pos.weighted = true;
    pos.mode = Mode::Add;
    eprintln!("bilinear: {}", check_gather(ctx, 72, pos));
}

/// Indices at or past the table's rows contribute nothing (the shader
/// skips them), for every tap count, mode and dtype.
#[test]
fn gather_skips_out_of_range_indices() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 200;
    for (i, dt) in DTYPES.into_iter().enumerate() {
        for taps in [1, 4] {
            let mut c = Case::new(19, taps, 33, 11, dt);
            c.out_of_range = true;
            c.weighted = taps == 4;
            c.mode = [Mode::Store, Mode::Add][(i + taps) % 2];
            seed += 1;
            eprintln!("out of range: {}", check_gather(ctx, seed, c));
        }
    }
}

/// A table over the binding cap is split into row ranges, one dispatch
/// each (odd n in half precision: chunks start mid-word); the result is the
/// same as unsplit, taps from different chunks summed across dispatches.
#[test]
fn gather_splits_tables_over_the_binding_limit() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 300;
    for (i, dt) in DTYPES.into_iter().enumerate() {
        for (taps, weighted, mode) in [(1, false, Mode::Store), (4, true, Mode::Add)] {
            let mut c = Case::new(23, taps, 13, 301, dt);
            c.weighted = weighted;
            c.mode = mode;
            c.grouped = i % 2 == 1;
            c.out_of_range = taps == 4;
            c.cap = Some(4096);
            seed += 1;
            eprintln!("split: {}", check_gather(ctx, seed, c));
        }
    }
}

/// Run one scatter: `m` rows of x (at element 3 of their buffer) to
/// distinct random rows of y `[rows, n]` (at element 5 of its buffer), some
/// destinations out of range when asked; the whole y buffer is compared.
fn check_scatter(ctx: &Context, seed: u64, m: usize, n: usize, rows: usize, mode: Mode, oob: bool) {
    let mut rng = SplitMix64::new(seed);
    let mut dest: Vec<u32> = (0..rows as u32).collect();
    for i in (1..dest.len()).rev() {
        dest.swap(i, rng.below(i + 1));
    }
    let mut idx: Vec<u32> = dest[..m.min(rows)].to_vec();
    if oob {
        idx.extend([rows as u32, rows as u32 + 7, u32::MAX]);
    }
    let m = idx.len();
    let x = common::rand(&mut rng, 3 + m * n);
    let y0 = common::rand(&mut rng, 5 + rows * n + 2);
    let xb = ctx.upload_f32("x.buf", &[x.len()], &x).unwrap();
    let yb = ctx.upload_f32("y.buf", &[y0.len()], &y0).unwrap();
    let xt = xb.slice(3, &[m, n], "x").unwrap();
    let yt = yb.slice(5, &[rows, n], "y").unwrap();
    let it = ctx.upload_u32("idx", &[m], &idx).unwrap();
    let a = ScatterArgs {
        label: "test",
        x: &xt,
        idx: &it,
        y: &yt,
        m,
        n,
        mode,
    };
    let d = scatter_gpu(ctx, &a).unwrap_or_else(|e| panic!("m={m} n={n}: {e}"));
    ctx.run("scatter", &[d]).unwrap();
    let got = ctx.download(&yb).unwrap();
    let mut want = y0.clone();
    scatter_cpu(&x[3..], &idx, &mut want[5..5 + rows * n], m, n, mode);
    let r = EXACT.compare(&got, &want);
    assert!(
        r.ok,
        "scatter m={m} n={n} rows={rows} {mode:?} oob={oob}: {r}"
    );
}

#[test]
fn scatter_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    let shapes = [
        (1, 1, 1),
        (3, wg - 1, 10),
        (17, wg + 1, 17),
        (100, 1000, 257),
        (4, 2049, 9),
    ];
    let mut seed = 400;
    for (i, &(m, n, rows)) in shapes.iter().enumerate() {
        for mode in [Mode::Store, Mode::Add] {
            seed += 1;
            check_scatter(ctx, seed, m, n, rows, mode, i % 2 == 1);
        }
        eprintln!("scatter m={m} n={n} rows={rows}: Store and Add exact");
    }
}

#[test]
fn host_checks_name_the_bad_element() {
    check_indices(&[0, 4, 2], 5).unwrap();
    check_indices(&[], 0).unwrap();
    expect_err(
        check_indices(&[0, 4, 5, 9], 5),
        &["gather", "`idx`", "element 2 is 5", "5 rows"],
    );
    check_destinations(&[3, 0, 2], 4).unwrap();
    expect_err(
        check_destinations(&[3, 0, 4], 4),
        &["scatter", "`idx`", "destination 2 is row 4"],
    );
    expect_err(
        check_destinations(&[3, 1, 2, 1], 4),
        &["destinations 1 and 3", "row 1", "distinct"],
    );
}

/// Bad input at the launchers is an error naming the kernel and argument.
#[test]
fn gather_and_scatter_reject_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let table = ctx.zeros("table", &[10, 8], Dtype::BF16).unwrap();
    let table_u = ctx.zeros("table_u", &[10, 8], Dtype::U32).unwrap();
    let idx = ctx.zeros("idx", &[4, 2], Dtype::U32).unwrap();
    let idx_f = ctx.zeros("idx_f", &[4, 2], Dtype::F32).unwrap();
    let w_short = ctx.zeros("w", &[7], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[4, 8], Dtype::F32).unwrap();
    let y_short = ctx.zeros("y_short", &[3, 8], Dtype::F32).unwrap();
    let a = GatherArgs::new("bad", &table, &idx, &y, 4, 2);
    gather_gpu(ctx, &a).unwrap();
    let mut b = a;
    b.table = &table_u;
    expect_err(gather_gpu(ctx, &b), &["gather `bad`", "`table`", "u32"]);
    let mut b = a;
    b.idx = &idx_f;
    expect_err(gather_gpu(ctx, &b), &["`idx`", "f32", "expected u32"]);
    let mut b = a;
    b.taps = 3;
    expect_err(gather_gpu(ctx, &b), &["`idx`", "at least 12"]);
    let mut b = a;
    b.taps = 0;
    expect_err(gather_gpu(ctx, &b), &["`taps`", "> 0"]);
    let mut b = a;
    b.n = 7;
    expect_err(gather_gpu(ctx, &b), &["`table`", "[rows, 7]"]);
    let mut b = a;
    b.weights = Some(&w_short);
    expect_err(gather_gpu(ctx, &b), &["`weights`", "at least 8"]);
    let mut b = a;
    b.y = &y_short;
    expect_err(gather_gpu(ctx, &b), &["`y`", "at least 32"]);
    let mut b = a;
    b.y_rows = RowMap::grouped(8, 2, 1, 0);
    expect_err(gather_gpu(ctx, &b), &["`y_rows`", "overlap"]);
    let yt = ctx.zeros("yt", &[40], Dtype::F32).unwrap();
    let tf = yt.slice(0, &[4, 8], "table_in_y").unwrap();
    let ty = yt.slice(32, &[1, 8], "y_in_table").unwrap();
    let b = GatherArgs::new("alias", &tf, &idx, &ty, 1, 2);
    expect_err(gather_gpu(ctx, &b), &["`table`", "shares a buffer", "`y`"]);
    let mut b = a;
    b.max_table_binding = Some(8);
    expect_err(
        gather_gpu(ctx, &b),
        &["`table`", "max_storage_buffer_binding_size"],
    );

    let x = ctx.zeros("x", &[4, 8], Dtype::F32).unwrap();
    let dst = ctx.zeros("dst", &[4], Dtype::U32).unwrap();
    let s = ScatterArgs {
        label: "bad",
        x: &x,
        idx: &dst,
        y: &y,
        m: 4,
        n: 8,
        mode: Mode::Store,
    };
    scatter_gpu(ctx, &s).unwrap();
    let mut b = s;
    b.m = 5;
    expect_err(
        scatter_gpu(ctx, &b),
        &["scatter `bad`", "`x`", "at least 40"],
    );
    let mut b = s;
    b.idx = &idx_f;
    expect_err(scatter_gpu(ctx, &b), &["`idx`", "f32"]);
    let mut b = s;
    b.n = 0;
    expect_err(scatter_gpu(ctx, &b), &["`n`", "> 0"]);
    let mut b = s;
    b.x = &y;
    expect_err(scatter_gpu(ctx, &b), &["`x`", "shares a buffer", "`y`"]);
}

/// The graph ops: a 4-tap weighted Gather added onto rows, a Scatter (Store
/// then Add) into them, and a SwiGLU, recorded into a graph, resolved and
/// run, against the CPU references.
#[test]
fn graph_ops_gather_scatter_swiglu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(900);
    let (m, n, rows, taps, ni) = (21, 40, 30, 4, 6);
    let table = quantize(&common::rand(&mut rng, rows * n), Dtype::F16);
    let idx: Vec<u32> = (0..m * taps).map(|_| rng.below(rows) as u32).collect();
    let weights = common::rand(&mut rng, m * taps);
    let y0 = common::rand(&mut rng, m * n);
    let feats = common::rand(&mut rng, ni * n);
    let dest: Vec<u32> = vec![3, 0, 20, 7, 8, 15];
    let gu = common::rand(&mut rng, m * 2 * n);
    let tt = ctx.upload("table", &[rows, n], Dtype::F16, &table).unwrap();
    let yt = ctx.upload_f32("y", &[m, n], &y0).unwrap();

    let mut g = Graph::new();
    let table_v = g.external(&tt);
    let y_v = g.external(&yt);
    let idx_v = g.constant_u32("idx", &[m, taps], idx.clone());
    let w_v = g.constant_f32("w", &[m, taps], weights.clone());
    let f_v = g.constant_f32("feats", &[ni, n], feats.clone());
    let d_v = g.constant_u32("dest", &[ni], dest.clone());
    let gu_v = g.constant_f32("gate_up", &[m, 2 * n], gu.clone());
    let act_v = g.persistent("act", &[m, n], Dtype::F32);
    g.op(Gather::new("pos", &table_v, &idx_v, &y_v)
        .rows(m)
        .taps(taps)
        .weights(&w_v)
        .add());
    g.op(Scatter::new("feats", &f_v, &d_v, &y_v).rows(ni));
    g.op(Scatter::new("deepstack", &f_v, &d_v, &y_v).rows(ni).add());
    g.op(Swiglu::new("act", &gu_v, &act_v).rows(m));
    let layout = Layout {
        lists: vec![("main", vec!["main"])],
    };
    let r = resolve(ctx, &g, &layout, "test").unwrap();
    ctx.run("graph", &r.lists[0]).unwrap();
    let got = ctx.download(&r.env.t(&y_v).unwrap()).unwrap();
    let got_act = ctx.download(&r.env.t(&act_v).unwrap()).unwrap();

    let mut want = y0.clone();
    let dense = RowMap::dense(n);
    let w = Some(&weights[..]);
    gather_cpu(&table, &idx, w, &mut want, dense, m, taps, n, Mode::Add);
    scatter_cpu(&feats, &dest, &mut want, ni, n, Mode::Store);
    scatter_cpu(&feats, &dest, &mut want, ni, n, Mode::Add);
    let rep = TOLERANCE.compare(&got, &want);
    assert!(rep.ok, "graph gather + scatter: {rep}");
    let mut want_act = vec![0.0; m * n];
    swiglu_cpu(&gu, &mut want_act, m, n);
    let rep2 = SWIGLU_TOLERANCE.compare(&got_act, &want_act);
    assert!(rep2.ok, "graph swiglu: {rep2}");
    eprintln!("graph ops: gather + scatter {rep}; swiglu {rep2}");
}
