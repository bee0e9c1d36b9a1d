//! 2-D convolution on the adapter against `conv2d_cpu` (f64): the three
//! geometries of the Wan2.2 VAE (3x3 pad 1, 3x3 stride 2 after
//! `ZeroPad2d(0, 1, 0, 1)`, 1x1), f32/f16/bf16 weights (two elements into
//! their buffer; taps 1 of a 1x1 3-D weight start mid-word), 2-D weights and one temporal tap of a causal
//! `[Cout, Cin, 3, 3, 3]` weight, with and without bias, store and fused
//! residual add, several frames, channel and pixel counts off the 64 x 64
//! tile and K off the 16-step, x and y at offsets inside larger buffers
//! (the whole y buffer compared, so a stray write fails); bad launches
//! rejected by name; the graph op recorded, resolved and run. Every case
//! runs on both kernels (the tiled one and, where the adapter has 8-lane
//! subgroups, the subgroup one).

mod common;

use common::expect_err;

use ewam::graph::ops_conv::Conv2d;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::conv2d::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::tensor::quantize;
use ewam::Context;

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::BF16];

#[derive(Clone, Copy, Debug)]
struct Case {
    s: ConvShape,
    dt: Dtype,
    bias: bool,
    residual: bool,
}

fn case(frames: usize, cin: usize, cout: usize, h: usize, w: usize, g: Geometry) -> Case {
    Case {
        s: ConvShape {
            frames,
            cin,
            h,
            w,
            cout,
            geometry: g,
            kt: 1,
            t: 0,
        },
        dt: Dtype::F32,
        bias: false,
        residual: false,
    }
}

/// The kernels this adapter can run: the tiled one, and the subgroup one
/// where subgroups of 8 lanes exist.
fn variants(ctx: &Context) -> Vec<Variant> {
    let mut v = vec![Variant::Tiled];
    if ewam::kernels::gpu::subgroup_available(ctx) {
        v.push(Variant::Subgroup);
    }
    v
}

/// Run one case on every kernel variant; returns the report line (worst
/// error over the variants and where).
fn check(ctx: &Context, seed: u64, c: Case) -> String {
    let mut rng = SplitMix64::new(seed);
    let s = c.s;
    let (kh, kw, ..) = s.geometry.dims();
    let (ho, wo) = s.out_hw();
    let (xo, yo, wofs) = (5, 3, 2);
    let x = common::rand(&mut rng, xo + s.x_len() + 2);
    let wq = quantize(&common::rand(&mut rng, wofs + s.w_len()), c.dt);
    let b = quantize(&common::rand(&mut rng, s.cout), c.dt);
    let y0 = common::rand(&mut rng, yo + s.y_len() + 7);
    let xb = ctx.upload_f32("x.buf", &[x.len()], &x).unwrap();
    let wb = ctx.upload("w.buf", &[wq.len()], c.dt, &wq).unwrap();
    let bt = ctx.upload("b", &[s.cout], c.dt, &b).unwrap();
    let xt = xb.slice(xo, &[s.frames, s.cin, s.h, s.w], "x").unwrap();
    let wshape: Vec<usize> = if s.kt == 1 {
        vec![s.cout, s.cin, kh, kw]
    } else {
        vec![s.cout, s.cin, s.kt, kh, kw]
    };
    let wt = wb.slice(wofs, &wshape, "w").unwrap();
    let mut want = y0.clone();
    let bias = c.bias.then_some(&b[..]);
    conv2d_cpu(&s, &x[xo..], &wq[wofs..], bias, &mut want[yo..], c.residual);
    let mut worst: Option<(Variant, ewam::kernels::Report)> = None;
    for v in variants(ctx) {
        let ybuf = ctx.upload_f32("y.buf", &[y0.len()], &y0).unwrap();
        let yt = ybuf.slice(yo, &[s.frames, s.cout, ho, wo], "y").unwrap();
        let mut a = Conv2dArgs::new("test", &xt, &wt, &yt, s.frames, s.h, s.w, s.geometry).tap(s.t);
        a.bias = c.bias.then_some(&bt);
        a.residual = c.residual;
        a.variant = v;
        assert_eq!(a.shape, s, "shape inferred from the weight");
        let d = conv2d_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?} {v:?}: {e}"));
        ctx.run("conv2d", &[d]).unwrap();
        let got = ctx.download(&ybuf).unwrap();
        let r = tolerance(s.k()).compare(&got, &want);
        assert!(r.ok, "conv2d {c:?} {v:?}: {r}");
        if worst
            .as_ref()
            .is_none_or(|(_, w)| r.worst_abs > w.worst_abs)
        {
            worst = Some((v, r));
        }
    }
    let (v, r) = worst.unwrap();
    let i = r.worst_index.saturating_sub(yo);
    let (pix, co) = (i % (ho * wo), (i / (ho * wo)) % s.cout.max(1));
    format!(
        "F={} {}->{} {}x{} -> {ho}x{wo} {:?} kt={} t={} {}{}{}: K={}, worst abs {:.2e} (rel {:.2e}, rel L2 {:.2e}, {v:?}) at y index {i} (frame {}, channel {co}, pixel ({}, {}))",
        s.frames, s.cin, s.cout, s.h, s.w, s.geometry, s.kt, s.t, c.dt,
        if c.bias { " bias" } else { "" },
        if c.residual { " residual" } else { "" },
        s.k(), r.worst_abs, r.worst_rel, r.rel_l2,
        i / (s.cout * ho * wo).max(1), pix / wo.max(1), pix % wo.max(1)
    )
}

/// Every geometry and weight dtype over shapes around the tile sizes
/// (channels 1, 63..65, 70, 130; pixel counts off 64; K off 16), frames
/// 1..3, bias and residual alternating.
#[test]
fn conv2d_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    // (frames, cin, cout, h, w)
    let shapes = [
        (1, 1, 1, 1, 1),
        (1, 3, 5, 7, 9),
        (2, 17, 65, 13, 11),
        (1, 12, 63, 16, 24),
        (3, 5, 70, 9, 10),
        (1, 33, 130, 6, 17),
    ];
    let geoms = [Geometry::Same3x3, Geometry::Down3x3, Geometry::Pointwise];
    let mut seed = 10;
    for (i, &(f, ci, co, h, w)) in shapes.iter().enumerate() {
        for (j, g) in geoms.into_iter().enumerate() {
            if g == Geometry::Down3x3 && (h < 2 || w < 2) {
                continue;
            }
            let mut c = case(f, ci, co, h, w, g);
            c.dt = DTYPES[(i + j) % 3];
            c.bias = (i + j) % 2 == 0;
            c.residual = (i + 2 * j) % 3 == 1;
            seed += 1;
            eprintln!("conv2d {}", check(ctx, seed, c));
        }
    }
}

/// The stride-2 downsampler on even and odd sizes (the extra zero row and
/// column at the bottom/right only reach the output for odd H, W), down to
/// the smallest frame it accepts (2 x 2).
#[test]
fn conv2d_down_odd_and_even_sizes() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 100;
    for (h, w) in [(2, 2), (2, 3), (3, 2), (8, 8), (9, 9), (10, 7), (33, 20)] {
        let mut c = case(1, 7, 9, h, w, Geometry::Down3x3);
        c.bias = true;
        seed += 1;
        let (ho, wo) = c.s.out_hw();
        assert_eq!((ho, wo), ((h - 2) / 2 + 1, (w - 2) / 2 + 1));
        eprintln!("down {}", check(ctx, seed, c));
    }
}

/// One temporal tap of a causal `[Cout, Cin, 3, kh, kw]` weight: the
/// default (the last, `weight[:, :, 2]`, what a single frame meets) and
/// the other two, every dtype.
#[test]
fn conv2d_temporal_tap_of_a_3d_weight() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 200;
    for (i, dt) in DTYPES.into_iter().enumerate() {
        for t in 0..3 {
            let g = [Geometry::Same3x3, Geometry::Pointwise][(i + t) % 2];
            let mut c = case(2, 19, 66, 11, 7, g);
            c.s.kt = 3;
            c.s.t = t;
            c.dt = dt;
            c.bias = t != 1;
            c.residual = t == 2;
            seed += 1;
            eprintln!("tap {}", check(ctx, seed, c));
        }
    }
}

/// The VAE's channel counts at a small frame: K = 160*9 = 1440 (the
/// tolerance's derivation case), 12 -> 160 (the patchified input conv) and
/// the 1x1 shortcut 160 -> 320, bf16 weights.
#[test]
fn conv2d_vae_channel_counts() {
    let Some(ctx) = common::ctx() else { return };
    let cases = [
        (160, 160, 12, 10, Geometry::Same3x3),
        (12, 160, 9, 14, Geometry::Same3x3),
        (160, 160, 12, 10, Geometry::Down3x3),
        (160, 320, 12, 10, Geometry::Pointwise),
    ];
    for (i, (ci, co, h, w, g)) in cases.into_iter().enumerate() {
        let mut c = case(1, ci, co, h, w, g);
        c.dt = Dtype::BF16;
        c.bias = true;
        c.residual = i == 0;
        eprintln!("vae {}", check(ctx, 300 + i as u64, c));
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn conv2d_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[1, 4, 5, 6], Dtype::F32).unwrap();
    let w = ctx.zeros("w", &[8, 4, 3, 3], Dtype::BF16).unwrap();
    let w3 = ctx.zeros("w3", &[8, 4, 3, 3, 3], Dtype::F16).unwrap();
    let w1 = ctx.zeros("w1", &[8, 4, 1, 1], Dtype::F32).unwrap();
    let wu = ctx.zeros("wu", &[8, 4, 3, 3], Dtype::U32).unwrap();
    let b = ctx.zeros("b", &[8], Dtype::F32).unwrap();
    let b7 = ctx.zeros("b7", &[7], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[1, 8, 5, 6], Dtype::F32).unwrap();
    let y_short = ctx.zeros("ys", &[1, 8, 5, 5], Dtype::F32).unwrap();
    let g = Geometry::Same3x3;
    let a = Conv2dArgs::new("bad", &x, &w, &y, 1, 5, 6, g);
    conv2d_gpu(ctx, &a).unwrap();
    conv2d_gpu(ctx, &Conv2dArgs::new("ok", &x, &w3, &y, 1, 5, 6, g)).unwrap();
    let b_ = Conv2dArgs::new("bad", &x, &w1, &y, 1, 5, 6, g);
    expect_err(
        conv2d_gpu(ctx, &b_),
        &["conv2d `bad`", "`weight`", "[8, 4, 3, 3]"],
    );
    let b_ = Conv2dArgs::new("bad", &x, &wu, &y, 1, 5, 6, g);
    expect_err(conv2d_gpu(ctx, &b_), &["`weight`", "u32"]);
    let b_ = Conv2dArgs::new("bad", &x, &w3, &y, 1, 5, 6, g).tap(3);
    expect_err(conv2d_gpu(ctx, &b_), &["`tap`", "3 temporal taps"]);
    let b_ = Conv2dArgs::new("bad", &x, &w, &y, 2, 5, 6, g);
    expect_err(conv2d_gpu(ctx, &b_), &["`x`", "at least 240"]);
    let b_ = Conv2dArgs::new("bad", &x, &w, &y_short, 1, 5, 6, g);
    expect_err(conv2d_gpu(ctx, &b_), &["`y`", "at least 240"]);
    let b_ = Conv2dArgs::new("bad", &x, &w, &y, 1, 1, 6, Geometry::Down3x3);
    expect_err(conv2d_gpu(ctx, &b_), &["`x`", "too small"]);
    let mut b_ = a;
    b_.bias = Some(&b7);
    expect_err(conv2d_gpu(ctx, &b_), &["`bias`", "[8]"]);
    let mut b_ = a;
    b_.bias = Some(&b);
    conv2d_gpu(ctx, &b_).unwrap();
    let both = ctx.zeros("both", &[400], Dtype::F32).unwrap();
    let xin = both.slice(0, &[1, 4, 5, 6], "x_in_y").unwrap();
    let yin = both.slice(120, &[1, 8, 5, 6], "y_in_x").unwrap();
    let b_ = Conv2dArgs::new("alias", &xin, &w1, &yin, 1, 5, 6, Geometry::Pointwise);
    expect_err(conv2d_gpu(ctx, &b_), &["`x`", "shares a buffer", "`y`"]);
}

/// The graph op: a 3x3 conv with bias, then a residual 1x1 onto its output
/// and a stride-2 conv of it, recorded, resolved and run.
#[test]
fn graph_op_conv2d() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(900);
    let (f, ci, co, h, w) = (2, 6, 10, 9, 13);
    // Weights scaled so that every intermediate stays unit-scale (the
    // tolerance's premise): |t| ~ 0.1 sqrt(54) / 3 ~ 0.25, |h| ~ 2 * 0.3 ...
    let scaled = |rng: &mut SplitMix64, n: usize, s: f32| -> Vec<f32> {
        common::rand(rng, n).into_iter().map(|v| v * s).collect()
    };
    let x = common::rand(&mut rng, f * ci * h * w);
    let w3 = quantize(&scaled(&mut rng, co * ci * 27, 0.1), Dtype::BF16);
    let b3 = common::rand(&mut rng, co);
    let w1 = scaled(&mut rng, co * co, 0.3);
    let wd = scaled(&mut rng, co * co * 9, 0.1);
    let w3t = ctx
        .upload("w3", &[co, ci, 3, 3, 3], Dtype::BF16, &w3)
        .unwrap();
    let mut g = Graph::new();
    let x_v = g.constant_f32("x", &[f, ci, h, w], x.clone());
    let w3_v = g.external(&w3t);
    let b3_v = g.constant_f32("b3", &[co], b3.clone());
    let w1_v = g.constant_f32("w1", &[co, co, 1, 1], w1.clone());
    let wd_v = g.constant_f32("wd", &[co, co, 3, 3], wd.clone());
    let h_v = g.persistent("h", &[f, co, h, w], Dtype::F32);
    let (ho, wo) = Geometry::Down3x3.out_size(h, w).unwrap();
    let d_v = g.persistent("d", &[f, co, ho, wo], Dtype::F32);
    let t_v = g.temp("t", &[f, co, h, w], Dtype::F32);
    g.op(Conv2d::new("c3", &x_v, &w3_v, &t_v, Geometry::Same3x3).bias(&b3_v));
    g.op(Conv2d::new("copy", &t_v, &w1_v, &h_v, Geometry::Pointwise));
    g.op(Conv2d::new("res", &t_v, &w1_v, &h_v, Geometry::Pointwise).residual());
    g.op(Conv2d::new("down", &h_v, &wd_v, &d_v, Geometry::Down3x3));
    let layout = Layout {
        lists: vec![("main", vec!["main"])],
    };
    let r = resolve(ctx, &g, &layout, "test").unwrap();
    ctx.run("graph", &r.lists[0]).unwrap();
    let got_h = ctx.download(&r.env.t(&h_v).unwrap()).unwrap();
    let got_d = ctx.download(&r.env.t(&d_v).unwrap()).unwrap();

    let sh = |cin, cout, kt, t, geometry| ConvShape {
        frames: f,
        cin,
        h,
        w,
        cout,
        geometry,
        kt,
        t,
    };
    let s3 = sh(ci, co, 3, 2, Geometry::Same3x3);
    let s1 = sh(co, co, 1, 0, Geometry::Pointwise);
    let mut t = vec![0.0; s3.y_len()];
    conv2d_cpu(&s3, &x, &w3, Some(&b3), &mut t, false);
    let mut hh = vec![0.0; s1.y_len()];
    conv2d_cpu(&s1, &t, &w1, None, &mut hh, false);
    conv2d_cpu(&s1, &t, &w1, None, &mut hh, true);
    let sd = sh(co, co, 1, 0, Geometry::Down3x3);
    let mut dd = vec![0.0; sd.y_len()];
    conv2d_cpu(&sd, &got_h, &wd, None, &mut dd, false);
    // h went through two rounded convolutions (the first's error passes
    // the second at a gain sum |w1| < 2): the terms of both, twice.
    let rh = tolerance(2 * (s3.k() + s1.k())).compare(&got_h, &hh);
    assert!(rh.ok, "graph conv h: {rh}");
    let rd = tolerance(sd.k()).compare(&got_d, &dd);
    assert!(rd.ok, "graph conv down: {rd}");
    eprintln!("graph conv2d: h {rh}; down {rd}");
}
