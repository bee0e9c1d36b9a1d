//! Wide single-head attention (the Wan VAE mid block's core) on the adapter
//! against `attention_wide_cpu` (f64): C in {8, 16, 64, 640}, N from 1 to
//! 500 off the tile size, 1-2 frames, qkv and out at offsets inside larger
//! buffers (the whole out buffer compared, so writes outside it show);
//! bad launches rejected by name; the graph op recorded, resolved and run.

mod common;

use common::expect_err;

use ewam::graph::ops_vae::WideAttention;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::attention_wide::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::Context;

/// Run one case; returns the report line.
fn check(ctx: &Context, seed: u64, (f, c, n): (usize, usize, usize)) -> String {
    let mut rng = SplitMix64::new(seed);
    let (qo, oo) = (5, 3);
    let len = f * c * n;
    let qkv = common::rand(&mut rng, qo + 3 * len + 2);
    let o0 = common::rand(&mut rng, oo + len + 4);
    let qb = ctx.upload_f32("qkv.buf", &[qkv.len()], &qkv).unwrap();
    let ob = ctx.upload_f32("out.buf", &[o0.len()], &o0).unwrap();
    let qt = qb.slice(qo, &[f, 3 * c, n], "qkv").unwrap();
    let ot = ob.slice(oo, &[f, c, n], "out").unwrap();
    let a = WideArgs {
        label: "test",
        qkv: &qt,
        out: &ot,
        frames: f,
        channels: c,
        pixels: n,
    };
    let d = attention_wide_gpu(ctx, &a).unwrap_or_else(|e| panic!("{f}x{c}x{n}: {e}"));
    ctx.run("attention_wide", &[d]).unwrap();
    let got = ctx.download(&ob).unwrap();
    let mut want = o0.clone();
    attention_wide_cpu(&qkv[qo..], &mut want[oo..oo + len], f, c, n);
    let r = tolerance(c, n).compare(&got, &want);
    assert!(r.ok, "attention_wide F={f} C={c} N={n}: {r}");
    let i = r.worst_index.saturating_sub(oo);
    format!(
        "F={f} C={c} N={n}: worst abs {:.2e} (rel {:.2e}, rel L2 {:.2e}, tol {:.2e}) at out index {i} (frame {}, channel {}, pixel {})",
        r.worst_abs, r.worst_rel, r.rel_l2, tolerance(c, n).atol,
        i / (c * n), (i / n) % c, i % n
    )
}

#[test]
fn attention_wide_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    let shapes = [
        (1, 8, 1),
        (2, 8, wg - 1),
        (1, 16, wg),
        (2, 16, wg + 1),
        (1, 64, 130),
        (2, 64, 7),
        (1, 640, 1),
        (1, 640, 77),
        (2, 640, 200),
        (1, 640, 500),
        (1, 1024, 33),
    ];
    for (s, &shape) in shapes.iter().enumerate() {
        let line = check(ctx, 100 + s as u64, shape);
        eprintln!("attention_wide {line}");
    }
}

#[test]
fn attention_wide_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let qkv = ctx.zeros("qkv", &[2, 24, 10], Dtype::F32).unwrap();
    let out = ctx.zeros("out", &[2, 8, 10], Dtype::F32).unwrap();
    let h = ctx.zeros("h", &[2, 24, 10], Dtype::F16).unwrap();
    let a = WideArgs {
        label: "bad",
        qkv: &qkv,
        out: &out,
        frames: 2,
        channels: 8,
        pixels: 10,
    };
    attention_wide_gpu(ctx, &a).unwrap();
    let mut b = a;
    b.frames = 3;
    expect_err(
        attention_wide_gpu(ctx, &b),
        &["attention_wide `bad`", "`qkv`", "at least 720"],
    );
    let mut b = a;
    b.qkv = &h;
    expect_err(attention_wide_gpu(ctx, &b), &["`qkv`", "f16"]);
    let mut b = a;
    b.channels = 0;
    expect_err(attention_wide_gpu(ctx, &b), &["`qkv`", "1..=1024"]);
    let mut b = a;
    b.channels = 2048;
    b.pixels = 0;
    expect_err(attention_wide_gpu(ctx, &b), &["`qkv`", "1..=1024"]);
    let mut b = a;
    b.out = &qkv;
    expect_err(attention_wide_gpu(ctx, &b), &["shares a buffer"]);
}

/// The graph op on `[F, 3C, H, W]` -> `[F, C, H, W]` values, shapes taken
/// from out.
#[test]
fn graph_op_wide_attention() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(901);
    let (f, c, h, w) = (2, 40, 5, 9);
    let qkv = common::rand(&mut rng, f * 3 * c * h * w);
    let mut gr = Graph::new();
    let q_v = gr.constant_f32("qkv", &[f, 3 * c, h, w], qkv.clone());
    let o_v = gr.persistent("o", &[f, c, h, w], Dtype::F32);
    gr.op(WideAttention::new("attn", &q_v, &o_v));
    let layout = Layout {
        lists: vec![("main", vec!["main"])],
    };
    let r = resolve(ctx, &gr, &layout, "test").unwrap();
    ctx.run("graph", &r.lists[0]).unwrap();
    let got = ctx.download(&r.env.t(&o_v).unwrap()).unwrap();
    let mut want = vec![0.0; f * c * h * w];
    attention_wide_cpu(&qkv, &mut want, f, c, h * w);
    let rep = tolerance(c, h * w).compare(&got, &want);
    assert!(rep.ok, "graph wide attention: {rep}");
    eprintln!("graph wide attention: {rep}");
    // Explicit dims equal to the defaults give the same launch.
    let mut g2 = Graph::new();
    let q2 = g2.constant_f32("qkv", &[f, 3 * c, h * w], qkv);
    let o2 = g2.persistent("o", &[f * c * h * w], Dtype::F32);
    g2.op(WideAttention::new("attn", &q2, &o2)
        .frames(f)
        .channels(c)
        .pixels(h * w));
    let r2 = resolve(ctx, &g2, &layout, "test").unwrap();
    ctx.run("graph", &r2.lists[0]).unwrap();
    let got2 = ctx.download(&r2.env.t(&o2).unwrap()).unwrap();
    assert_eq!(got, got2, "explicit dims");
}
