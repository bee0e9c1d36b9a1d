//! GQA attention with per-row key ranges on the adapter against the f64
//! two-pass CPU reference: heads / kv_heads 1/1, 2/2, 4/2, 8/2 and 16/8,
//! head_dim 8, 16, 64 and 128, query rows from 1 to 70 (around and between
//! multiples of the 16-row tile), causal, block-diagonal (images of random
//! sizes) and random ranges with empty rows over more keys than queries; Q,
//! K and V as column blocks of one fused buffer (ld > width, column
//! offsets, grouped row maps with a first-row offset) or from separate
//! buffers; the output at a column offset inside a wider buffer that is
//! compared whole, so a write outside its rows and columns shows up. Also
//! the graph op and bad arguments.

mod common;

use common::expect_err;

use ewam::graph::ops_vl::AttentionGqa;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::attention_gqa::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap, Tensor};
use ewam::Context;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Ranges {
    Causal,
    /// Block-diagonal over images of random sizes.
    Blocks,
    /// Random (lo, hi) per row over `m + 5` keys, some rows empty.
    Random,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    m: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    ranges: Ranges,
    /// Q, K, V in one fused buffer (else three buffers).
    fused: bool,
    /// Q and output rows through grouped maps with a first-row offset.
    grouped: bool,
}

fn make_ranges(rng: &mut SplitMix64, c: &Case) -> (Vec<u32>, usize) {
    match c.ranges {
        Ranges::Causal => (causal_ranges(c.m), c.m),
        Ranges::Blocks => {
            let mut lens = Vec::new();
            let mut left = c.m;
            while left > 0 {
                let l = (1 + rng.below(24)).min(left);
                lens.push(l);
                left -= l;
            }
            (block_ranges(&lens), c.m)
        }
        Ranges::Random => {
            let n = c.m + 5;
            let r = (0..c.m)
                .flat_map(|_| {
                    let a = rng.below(n + 1) as u32;
                    let b = rng.below(n + 1) as u32;
                    // One row in 5 empty (lo == hi).
                    if rng.below(5) == 0 {
                        [a, a]
                    } else {
                        [a.min(b), a.max(b)]
                    }
                })
                .collect();
            (r, n)
        }
    }
}

/// Host operands: (buffer, rows, column) of q, k, v and the output.
struct Host {
    bufs: Vec<Vec<f32>>,
    q: (usize, RowMap, usize),
    k: (usize, RowMap, usize),
    v: (usize, RowMap, usize),
    out: (Vec<f32>, RowMap, usize),
}

fn host(rng: &mut SplitMix64, c: &Case, n_keys: usize) -> Host {
    let d = c.head_dim;
    let (qw, kw) = (c.heads * d, c.kv_heads * d);
    let grouped = |ld| {
        if c.grouped {
            RowMap::grouped(ld, 6, 9, 1)
        } else {
            RowMap::dense(ld)
        }
    };
    let len = |rows: RowMap, n: usize| rows.extent(n.max(1), rows.ld) + rows.ld;
    // Output: 2 spare columns before and 5 after, every buffer random.
    let out_rows = grouped(qw + 7);
    let out = common::rand(rng, len(out_rows, c.m));
    let out = (out, out_rows, 2);
    if c.fused {
        let ld = qw + 2 * kw + 3;
        // One map for queries and keys: grouped only when n_keys == m.
        let rows = if n_keys == c.m {
            grouped(ld)
        } else {
            RowMap::dense(ld)
        };
        let buf = common::rand(rng, len(rows, c.m.max(n_keys)));
        Host {
            bufs: vec![buf],
            q: (0, rows, 0),
            k: (0, rows, qw),
            v: (0, rows, qw + kw),
            out,
        }
    } else {
        let (qr, kr, vr) = (grouped(qw + 1), RowMap::dense(kw + 4), RowMap::dense(kw));
        Host {
            bufs: vec![
                common::rand(rng, len(qr, c.m)),
                common::rand(rng, len(kr, n_keys)),
                common::rand(rng, len(vr, n_keys)),
            ],
            q: (0, qr, 1),
            k: (1, kr, 3),
            v: (2, vr, 0),
            out,
        }
    }
}

/// Run one case; returns the worst absolute error.
fn check(ctx: &Context, seed: u64, c: Case) -> f32 {
    let mut rng = SplitMix64::new(seed);
    let (ranges, n_keys) = make_ranges(&mut rng, &c);
    check_ranges(&ranges, c.m, n_keys).unwrap();
    let h = host(&mut rng, &c, n_keys);
    let ts: Vec<Tensor> = h
        .bufs
        .iter()
        .map(|b| ctx.upload_f32("qkv", &[b.len()], b).unwrap())
        .collect();
    let ot = ctx.upload_f32("out", &[h.out.0.len()], &h.out.0).unwrap();
    let rt = ctx.upload_u32("ranges", &[c.m, 2], &ranges).unwrap();
    let cols = Cols {
        q: h.q.2,
        k: h.k.2,
        v: h.v.2,
        out: h.out.2,
    };
    let scale = 1.0 / (c.head_dim as f32).sqrt();
    let a = GqaArgs {
        label: "test",
        q: (&ts[h.q.0], h.q.1),
        k: (&ts[h.k.0], h.k.1),
        v: (&ts[h.v.0], h.v.1),
        out: (&ot, h.out.1),
        cols,
        m: c.m,
        n_keys,
        heads: c.heads,
        kv_heads: c.kv_heads,
        head_dim: c.head_dim,
        ranges: &rt,
        scale,
    };
    let d = attention_gqa_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?}: {e}"));
    ctx.run("attention_gqa test", &[d]).unwrap();
    let got = ctx.download(&ot).unwrap();

    let mut want = h.out.0.clone();
    let cpu = GqaCpu {
        q: (&h.bufs[h.q.0], h.q.1),
        k: (&h.bufs[h.k.0], h.k.1),
        v: (&h.bufs[h.v.0], h.v.1),
        cols,
        m: c.m,
        n_keys,
        heads: c.heads,
        kv_heads: c.kv_heads,
        head_dim: c.head_dim,
        ranges: &ranges,
        scale,
    };
    attention_gqa_cpu(&cpu, &mut want, h.out.1);
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "{c:?}: {r}");
    r.worst_abs
}

#[test]
fn attention_gqa_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 500;
    let (mut worst, mut count) = (0.0f32, 0);
    let heads = [(1, 1), (2, 2), (4, 2), (8, 2), (16, 8)];
    let ms = [1, 5, 16, 17, 31, 33, 48, 70];
    for (i, &head_dim) in [8, 16, 64, 128].iter().enumerate() {
        for (j, &(h, kvh)) in heads.iter().enumerate() {
            for (k, &ranges) in [Ranges::Causal, Ranges::Blocks, Ranges::Random]
                .iter()
                .enumerate()
            {
                let s = i + 2 * j + k;
                let c = Case {
                    m: ms[(3 * i + j + 5 * k) % ms.len()],
                    heads: h,
                    kv_heads: kvh,
                    head_dim,
                    ranges,
                    fused: s % 3 != 2,
                    grouped: s % 2 == 1,
                };
                seed += 1;
                worst = worst.max(check(ctx, seed, c));
                count += 1;
            }
        }
    }
    eprintln!("attention_gqa: {count} cases pass, worst abs error {worst:.2e}");
}

/// Every query row count from 1 to 40 once (around the tile edges), causal,
/// at Qwen3-VL's text grouping.
#[test]
fn attention_gqa_every_row_count() {
    let Some(ctx) = common::ctx() else { return };
    let mut worst = 0.0f32;
    for m in 1..=40 {
        let c = Case {
            m,
            heads: 4,
            kv_heads: 2,
            head_dim: 16,
            ranges: if m % 2 == 0 {
                Ranges::Causal
            } else {
                Ranges::Blocks
            },
            fused: true,
            grouped: m % 3 == 0,
        };
        worst = worst.max(check(ctx, 900 + m as u64, c));
    }
    eprintln!("attention_gqa m = 1..=40: worst abs error {worst:.2e}");
}

/// All rows empty: zeros, no NaN (l = 0 everywhere).
#[test]
fn attention_gqa_empty_ranges_give_zeros() {
    let Some(ctx) = common::ctx() else { return };
    let (m, heads, d) = (19, 2, 8);
    let qkv = ctx
        .upload_f32("qkv", &[m * 3 * heads * d], &vec![1.0; m * 3 * heads * d])
        .unwrap();
    let out = ctx
        .upload_f32("out", &[m * heads * d], &vec![f32::NAN; m * heads * d])
        .unwrap();
    let ranges: Vec<u32> = (0..m as u32).flat_map(|r| [r, r]).collect();
    let rt = ctx.upload_u32("ranges", &[m, 2], &ranges).unwrap();
    let rows = RowMap::dense(3 * heads * d);
    let a = GqaArgs {
        label: "empty",
        q: (&qkv, rows),
        k: (&qkv, rows),
        v: (&qkv, rows),
        out: (&out, RowMap::dense(heads * d)),
        cols: Cols {
            q: 0,
            k: heads * d,
            v: 2 * heads * d,
            out: 0,
        },
        m,
        n_keys: m,
        heads,
        kv_heads: heads,
        head_dim: d,
        ranges: &rt,
        scale: 1.0,
    };
    let disp = attention_gqa_gpu(ctx, &a).unwrap();
    ctx.run("empty", &[disp]).unwrap();
    let got = ctx.download(&out).unwrap();
    assert!(got.iter().all(|&x| x == 0.0), "{:?}", &got[..8]);
}

/// The graph op (fused qkv, builder columns and ld, default scale) resolves
/// to the same result as the kernel.
#[test]
fn attention_gqa_graph_op() {
    let Some(ctx) = common::ctx() else { return };
    let (m, heads, kvh, d) = (23, 4, 2, 16);
    let (qw, kw) = (heads * d, kvh * d);
    let ld = qw + 2 * kw;
    let mut rng = SplitMix64::new(77);
    let buf = common::rand(&mut rng, m * ld);
    let ranges = causal_ranges(m);

    let mut g = Graph::new();
    let qkv = g.constant_f32("qkv", &[m, ld], buf.clone());
    let rv = g.constant_u32("ranges", &[m, 2], ranges.clone());
    let out = g.persistent("out", &[m, qw], Dtype::F32);
    g.op(AttentionGqa::new("vl.attn", &qkv, &out)
        .rows(m, m)
        .heads(heads, kvh)
        .head_dim(d)
        .cols(0, qw, qw + kw)
        .ld(ld)
        .ranges(&rv));
    let layout = Layout {
        lists: vec![("all", vec!["main"])],
    };
    let res = resolve(ctx, &g, &layout, "gqa graph").unwrap();
    ctx.run("gqa graph", &res.lists[0]).unwrap();
    let got = ctx.download(&res.env.t(&out).unwrap()).unwrap();

    let rows = RowMap::dense(ld);
    let cpu = GqaCpu {
        q: (&buf, rows),
        k: (&buf, rows),
        v: (&buf, rows),
        cols: Cols {
            q: 0,
            k: qw,
            v: qw + kw,
            out: 0,
        },
        m,
        n_keys: m,
        heads,
        kv_heads: kvh,
        head_dim: d,
        ranges: &ranges,
        scale: 1.0 / (d as f32).sqrt(),
    };
    let mut want = vec![0.0; m * qw];
    attention_gqa_cpu(&cpu, &mut want, RowMap::dense(qw));
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "graph op: {r}");
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn attention_gqa_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let (m, d) = (4, 16);
    let qkv = ctx.zeros("qkv", &[m, 4 * d], Dtype::F32).unwrap();
    let out = ctx.zeros("out", &[m, 2 * d], Dtype::F32).unwrap();
    let ranges = ctx.upload_u32("r", &[m, 2], &causal_ranges(m)).unwrap();
    let franges = ctx.zeros("rf", &[m, 2], Dtype::F32).unwrap();
    let rows = RowMap::dense(4 * d);
    let base = GqaArgs {
        label: "bad",
        q: (&qkv, rows),
        k: (&qkv, rows),
        v: (&qkv, rows),
        out: (&out, RowMap::dense(2 * d)),
        cols: Cols {
            q: 0,
            k: 2 * d,
            v: 3 * d,
            out: 0,
        },
        m,
        n_keys: m,
        heads: 2,
        kv_heads: 1,
        head_dim: d,
        ranges: &ranges,
        scale: 0.25,
    };
    assert!(attention_gqa_gpu(ctx, &base).is_ok());
    let mut a = base;
    a.kv_heads = 3;
    expect_err(
        attention_gqa_gpu(ctx, &a),
        &["attention_gqa `bad`", "`kv_heads`"],
    );
    let mut a = base;
    a.head_dim = 10;
    expect_err(attention_gqa_gpu(ctx, &a), &["`head_dim`", "multiple of 4"]);
    let mut a = base;
    a.head_dim = 132;
    expect_err(attention_gqa_gpu(ctx, &a), &["`head_dim`", "up to 128"]);
    // V's columns run past the row: 3 d + d + 1 > ld.
    let mut a = base;
    a.cols.v = 3 * d + 1;
    expect_err(attention_gqa_gpu(ctx, &a), &["`v.rows.ld`"]);
    let mut a = base;
    a.n_keys = m + 1;
    expect_err(attention_gqa_gpu(ctx, &a), &["`k`", "at least"]);
    let mut a = base;
    a.ranges = &franges;
    expect_err(attention_gqa_gpu(ctx, &a), &["`ranges`", "u32"]);
    let mut a = base;
    a.scale = f32::NAN;
    expect_err(attention_gqa_gpu(ctx, &a), &["`scale`"]);
    let mut a = base;
    a.out = (&qkv, rows);
    expect_err(attention_gqa_gpu(ctx, &a), &["`q`", "shares a buffer"]);
    // Host ranges: length and bounds.
    expect_err(check_ranges(&[0, 1, 0, 3], 2, 2), &["row 1", "[0, 3)"]);
}
