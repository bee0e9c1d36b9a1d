//! Channel RMS norm on the adapter against `channel_norm_cpu` (f64): with
//! and without SiLU, with and without bias, f32/f16/bf16 gamma (two elements
//! into its buffer), frames 1..3, channel counts 1..640 and
//! pixel counts off the workgroup size, x and y at offsets inside larger
//! buffers (the whole y buffer compared); a zero column (the 1e-12 floor);
//! bad launches rejected by name; the graph op recorded, resolved and run.

mod common;

use common::expect_err;

use ewam::graph::ops_conv::ChannelNorm;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::channel_norm::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::tensor::quantize;
use ewam::Context;

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::BF16];

/// Run one case (pixel 0 of frame 0 all zeros when `zero_col`); returns
/// the report line.
#[allow(clippy::too_many_arguments)]
fn check(
    ctx: &Context,
    seed: u64,
    (f, c, p): (usize, usize, usize),
    dt: Dtype,
    bias: bool,
    silu: bool,
    zero_col: bool,
) -> String {
    let mut rng = SplitMix64::new(seed);
    let n = f * c * p;
    let (xo, yo, go) = (3, 2, 2);
    let mut x = common::rand(&mut rng, xo + n + 1);
    if zero_col {
        for ch in 0..c {
            x[xo + ch * p] = 0.0;
        }
    }
    let g = quantize(&common::rand(&mut rng, go + c), dt);
    let b = quantize(&common::rand(&mut rng, c), dt);
    let y0 = common::rand(&mut rng, yo + n + 5);
    let xb = ctx.upload_f32("x.buf", &[x.len()], &x).unwrap();
    let gb = ctx.upload("g.buf", &[g.len()], dt, &g).unwrap();
    let bt = ctx.upload("b", &[c, 1, 1], dt, &b).unwrap();
    let ybuf = ctx.upload_f32("y.buf", &[y0.len()], &y0).unwrap();
    let xt = xb.slice(xo, &[f, c, p], "x").unwrap();
    let gt = gb.slice(go, &[c, 1, 1], "gamma").unwrap();
    let yt = ybuf.slice(yo, &[f, c, p], "y").unwrap();
    let a = ChannelNormArgs {
        label: "test",
        x: &xt,
        gamma: &gt,
        bias: bias.then_some(&bt),
        y: &yt,
        frames: f,
        channels: c,
        pixels: p,
        silu,
    };
    let d = channel_norm_gpu(ctx, &a).unwrap_or_else(|e| panic!("{f}x{c}x{p}: {e}"));
    ctx.run("channel_norm", &[d]).unwrap();
    let got = ctx.download(&ybuf).unwrap();
    let mut want = y0.clone();
    let bv = bias.then_some(&b[..]);
    channel_norm_cpu(&x[xo..], &g[go..], bv, &mut want[yo..yo + n], f, c, p, silu);
    let r = tolerance(c).compare(&got, &want);
    assert!(
        r.ok,
        "channel_norm F={f} C={c} P={p} {dt} bias={bias} silu={silu}: {r}"
    );
    let i = r.worst_index.saturating_sub(yo);
    format!(
        "F={f} C={c} P={p} {dt}{}{}: worst abs {:.2e} (rel {:.2e}, rel L2 {:.2e}) at y index {i} (frame {}, channel {}, pixel {})",
        if bias { " bias" } else { "" },
        if silu { " silu" } else { "" },
        r.worst_abs, r.worst_rel, r.rel_l2,
        i / (c * p), (i / p) % c, i % p
    )
}

#[test]
fn channel_norm_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    let shapes = [
        (1, 1, 1),
        (1, 3, wg - 1),
        (2, 16, wg + 1),
        (3, 48, 130),
        (1, 160, 200),
        (1, 640, 77),
        (2, 96, 1000),
    ];
    let mut seed = 1;
    for (i, &s) in shapes.iter().enumerate() {
        for (k, silu) in [false, true].into_iter().enumerate() {
            let dt = DTYPES[(i + k) % 3];
            seed += 1;
            let line = check(ctx, seed, s, dt, (i + k) % 2 == 1, silu, false);
            eprintln!("channel_norm {line}");
        }
    }
}

/// A column of zeros normalises to zeros (the norm is floored at 1e-12,
/// no NaN), SiLU(0) = 0, plus the bias when there is one.
#[test]
fn channel_norm_zero_column() {
    let Some(ctx) = common::ctx() else { return };
    for (i, dt) in DTYPES.into_iter().enumerate() {
        let line = check(ctx, 50 + i as u64, (2, 12, 9), dt, i == 1, i != 0, true);
        eprintln!("zero column {line}");
    }
}

#[test]
fn channel_norm_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[2, 8, 10], Dtype::F32).unwrap();
    let g = ctx.zeros("g", &[8], Dtype::BF16).unwrap();
    let g7 = ctx.zeros("g7", &[7], Dtype::BF16).unwrap();
    let gu = ctx.zeros("gu", &[8], Dtype::U32).unwrap();
    let y = ctx.zeros("y", &[2, 8, 10], Dtype::F32).unwrap();
    let a = ChannelNormArgs {
        label: "bad",
        x: &x,
        gamma: &g,
        bias: None,
        y: &y,
        frames: 2,
        channels: 8,
        pixels: 10,
        silu: true,
    };
    channel_norm_gpu(ctx, &a).unwrap();
    let mut b = a;
    b.gamma = &g7;
    expect_err(
        channel_norm_gpu(ctx, &b),
        &["channel_norm `bad`", "`gamma`", "8 elements"],
    );
    let mut b = a;
    b.gamma = &gu;
    expect_err(channel_norm_gpu(ctx, &b), &["`gamma`", "u32"]);
    let mut b = a;
    b.bias = Some(&g7);
    expect_err(channel_norm_gpu(ctx, &b), &["`bias`", "8 elements"]);
    let mut b = a;
    b.frames = 3;
    expect_err(channel_norm_gpu(ctx, &b), &["`x`", "at least 240"]);
    let mut b = a;
    b.channels = 0;
    expect_err(channel_norm_gpu(ctx, &b), &["`x`", "> 0"]);
    let mut b = a;
    b.y = &x;
    expect_err(channel_norm_gpu(ctx, &b), &["shares a buffer"]);
}

/// The graph op: norm -> SiLU of a `[F, C, H, W]` value, then a plain norm
/// with bias of the result.
#[test]
fn graph_op_channel_norm() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(900);
    let (f, c, h, w) = (2, 20, 7, 9);
    let x = common::rand(&mut rng, f * c * h * w);
    let g = quantize(&common::rand(&mut rng, c), Dtype::F16);
    let b = common::rand(&mut rng, c);
    let gt = ctx.upload("g", &[c, 1, 1], Dtype::F16, &g).unwrap();
    let mut gr = Graph::new();
    let x_v = gr.constant_f32("x", &[f, c, h, w], x.clone());
    let g_v = gr.external(&gt);
    let b_v = gr.constant_f32("b", &[c], b.clone());
    let t_v = gr.temp("t", &[f, c, h, w], Dtype::F32);
    let y_v = gr.persistent("y", &[f, c, h, w], Dtype::F32);
    gr.op(ChannelNorm::new("n1", &x_v, &g_v, &t_v).silu());
    gr.op(ChannelNorm::new("n2", &t_v, &g_v, &y_v).bias(&b_v));
    let layout = Layout {
        lists: vec![("main", vec!["main"])],
    };
    let r = resolve(ctx, &gr, &layout, "test").unwrap();
    ctx.run("graph", &r.lists[0]).unwrap();
    let got = ctx.download(&r.env.t(&y_v).unwrap()).unwrap();
    let p = h * w;
    let mut t = vec![0.0; x.len()];
    channel_norm_cpu(&x, &g, None, &mut t, f, c, p, true);
    let mut want = vec![0.0; x.len()];
    channel_norm_cpu(&t, &g, Some(&b), &mut want, f, c, p, false);
    // Two norms in sequence: the first's error passes through the second
    // at unit gain (a norm is scale-invariant), so twice the bound.
    let tol = tolerance(2 * c + 40);
    let rep = tol.compare(&got, &want);
    assert!(rep.ok, "graph channel norm: {rep}");
    eprintln!("graph channel norm: {rep}");
}
