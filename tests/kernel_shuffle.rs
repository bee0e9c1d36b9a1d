//! Nearest 2x upsampling and the pixel shuffles (AvgDown3D / DupUp3D on
//! single frames and chunks, patchify / unpatchify) on the adapter against
//! `shuffle_cpu`; x and y at offsets inside larger buffers (the whole y
//! buffer compared); round trips; bad launches rejected by name; the graph
//! op (patchify -> AvgDown3D -> DupUp3D first chunk -> unpatchify ->
//! upsample) recorded, resolved and run; the clamped variants (the
//! decoder's last unpatchify into [-1, 1]) on data beyond the range.

mod common;

use common::expect_err;

use ewam::graph::ops_conv::Resample;
use ewam::graph::{resolve, Graph, Layout};
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::shuffle::*;
use ewam::Context;

/// Run `op` on a random `[f, c, h, w]`; returns the output and a report line.
fn check(ctx: &Context, seed: u64, op: Shuffle, dims: [usize; 4]) -> (Vec<f32>, String) {
    check_clamped(ctx, seed, op, None, dims, 1.0)
}

/// [`check`] with the outputs clamped, on data scaled by `scale`.
fn check_clamped(
    ctx: &Context,
    seed: u64,
    op: Shuffle,
    clamp: Option<(f32, f32)>,
    dims: [usize; 4],
    scale: f32,
) -> (Vec<f32>, String) {
    let mut rng = SplitMix64::new(seed);
    let [f, c, h, w] = dims;
    let n = f * c * h * w;
    let out = op.out_dims(f, c, h, w).unwrap();
    let m: usize = out.iter().product();
    let (xo, yo) = (3, 5);
    let x: Vec<f32> = common::rand(&mut rng, xo + n + 2)
        .into_iter()
        .map(|v| v * scale)
        .collect();
    let y0 = common::rand(&mut rng, yo + m + 3);
    let xb = ctx.upload_f32("x.buf", &[x.len()], &x).unwrap();
    let ybuf = ctx.upload_f32("y.buf", &[y0.len()], &y0).unwrap();
    let xt = xb.slice(xo, &dims, "x").unwrap();
    let yt = ybuf.slice(yo, &out, "y").unwrap();
    let a = ShuffleArgs {
        label: "test",
        x: &xt,
        y: &yt,
        frames: f,
        channels: c,
        h,
        w,
        op,
        clamp,
    };
    let d = shuffle_gpu(ctx, &a).unwrap_or_else(|e| panic!("{op:?} {dims:?}: {e}"));
    ctx.run("shuffle", &[d]).unwrap();
    let got = ctx.download(&ybuf).unwrap();
    let mut want = y0.clone();
    let y = shuffle_clamp_cpu(op, clamp, &x[xo..xo + n], dims).unwrap();
    want[yo..yo + m].copy_from_slice(&y);
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "{op:?} {clamp:?} {dims:?}: {r}");
    let line = format!(
        "{op:?} clamp {clamp:?} {dims:?} -> {out:?}: worst abs {:.2e} at y index {}",
        r.worst_abs,
        r.worst_index.saturating_sub(yo)
    );
    (got[yo..yo + m].to_vec(), line)
}

#[test]
fn shuffles_match_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let cases: Vec<(Shuffle, [usize; 4])> = vec![
        (Shuffle::Upsample2x, [1, 1, 1, 1]),
        (Shuffle::Upsample2x, [2, 5, 7, 9]),
        (Shuffle::patchify(), [1, 3, 10, 14]),
        (Shuffle::patchify(), [2, 3, 6, 4]),
        (Shuffle::unpatchify(), [1, 12, 5, 7]),
        // AvgDown3D 16 -> 32 (ft 1 and 2), 32 -> 64 (ft 2), 64 -> 64 (ft 1)
        (Shuffle::avg_down(16, 32, 1), [1, 16, 6, 10]),
        (Shuffle::avg_down(16, 32, 2), [1, 16, 6, 10]),
        (Shuffle::avg_down(32, 64, 2), [2, 32, 4, 2]),
        (Shuffle::avg_down(64, 64, 1), [1, 64, 2, 6]),
        // DupUp3D as in the decoder: 64 -> 64 (ft 2), 64 -> 32 (ft 1), first
        // chunk and later chunks of 1 and 2 frames
        (Shuffle::dup_up(64, 64, 2, true), [1, 64, 3, 5]),
        (Shuffle::dup_up(64, 64, 2, false), [2, 64, 3, 2]),
        (Shuffle::dup_up(64, 32, 1, false), [1, 64, 4, 3]),
        (Shuffle::dup_up(48, 24, 1, true), [3, 48, 2, 2]),
    ];
    for (i, (op, dims)) in cases.into_iter().enumerate() {
        let (_, line) = check(ctx, 10 + i as u64, op, dims);
        eprintln!("shuffle {line}");
    }
}

/// Clamped outputs (any op, the decoder's unpatchify above all) on data in
/// [-3, 3]: exactly the reference's clamp; values outside the buffer view
/// untouched (the whole y buffer is compared).
#[test]
fn clamped_shuffles_match_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let unit = Some((-1.0, 1.0));
    type Case = (Shuffle, Option<(f32, f32)>, [usize; 4]);
    let cases: Vec<Case> = vec![
        (Shuffle::unpatchify(), unit, [1, 12, 5, 7]),
        (Shuffle::unpatchify(), unit, [4, 12, 3, 5]),
        (Shuffle::unpatchify(), Some((-0.5, 0.25)), [2, 8, 7, 3]),
        (Shuffle::Upsample2x, unit, [2, 3, 5, 9]),
        (Shuffle::patchify(), Some((0.0, 2.0)), [1, 3, 6, 10]),
        (Shuffle::dup_up(8, 8, 2, true), unit, [1, 8, 3, 5]),
        (
            Shuffle::dup_up(8, 4, 2, false),
            Some((-2.0, -2.0)),
            [2, 8, 3, 2],
        ),
    ];
    let mut clamped = 0;
    for (i, (op, clamp, dims)) in cases.into_iter().enumerate() {
        let (y, line) = check_clamped(ctx, 70 + i as u64, op, clamp, dims, 3.0);
        let (lo, hi) = clamp.unwrap();
        assert!(y.iter().all(|v| (lo..=hi).contains(v)), "{line}");
        clamped += y.iter().filter(|&&v| v == lo || v == hi).count();
        eprintln!("shuffle {line}");
    }
    assert!(clamped > 100, "the data reach beyond the ranges: {clamped}");
}

/// For one frame with ft = 2 every other group of AvgDown3D's output is
/// the padded zero frame's: with G = 4 (160 -> 320 at this scale: 8 -> 16)
/// output channel o = 2 c + it averages tap it of input channel c, and the
/// zero frame is tap 0 (padded in front): even channels are exactly 0.
#[test]
fn avg_down_single_frame_zero_channels() {
    let Some(ctx) = common::ctx() else { return };
    let (y, line) = check(ctx, 40, Shuffle::avg_down(8, 16, 2), [1, 8, 4, 6]);
    let plane = 2 * 3;
    for o in 0..16 {
        let zero = y[o * plane..(o + 1) * plane].iter().all(|&v| v == 0.0);
        assert_eq!(zero, o % 2 == 0, "output channel {o}");
    }
    eprintln!("zero channels {line}");
}

/// unpatchify inverts patchify, and the CPU references agree (exactly).
#[test]
fn patchify_round_trip() {
    let mut rng = SplitMix64::new(50);
    let dims = [2, 3, 8, 6];
    let x = common::rand(&mut rng, dims.iter().product());
    let p = shuffle_cpu(Shuffle::patchify(), &x, dims).unwrap();
    let back = shuffle_cpu(Shuffle::unpatchify(), &p, [2, 12, 4, 3]).unwrap();
    assert_eq!(back, x);
    // patchify's channel c*4 + pw*2 + ph: channel 1 is (ph 1, pw 0).
    assert_eq!(p[12], x[6]);
}

#[test]
fn shuffle_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx
        .zeros("x", &[1, 6, 5, 4], ewam::kernels::Dtype::F32)
        .unwrap();
    let y = ctx
        .zeros("y", &[1, 6, 10, 8], ewam::kernels::Dtype::F32)
        .unwrap();
    let mut a = ShuffleArgs {
        label: "bad",
        x: &x,
        y: &y,
        frames: 1,
        channels: 6,
        h: 5,
        w: 4,
        op: Shuffle::Upsample2x,
        clamp: None,
    };
    shuffle_gpu(ctx, &a).unwrap();
    a.clamp = Some((1.0, -1.0));
    expect_err(
        shuffle_gpu(ctx, &a),
        &["shuffle `bad`", "`clamp`", "lo <= hi"],
    );
    a.clamp = Some((f32::NAN, 1.0));
    expect_err(shuffle_gpu(ctx, &a), &["`clamp`"]);
    a.clamp = None;
    a.op = Shuffle::patchify();
    expect_err(
        shuffle_gpu(ctx, &a),
        &["shuffle `bad`", "`op`", "divisible by 2"],
    );
    a.op = Shuffle::avg_down(6, 7, 1);
    a.h = 4;
    expect_err(shuffle_gpu(ctx, &a), &["`op`", "group"]);
    a.op = Shuffle::dup_up(6, 5, 2, false);
    expect_err(shuffle_gpu(ctx, &a), &["`op`", "repeats"]);
    a.op = Shuffle::Upsample2x;
    a.frames = 2;
    expect_err(shuffle_gpu(ctx, &a), &["`x`", "at least 192"]);
    a.frames = 1;
    a.y = &x;
    expect_err(shuffle_gpu(ctx, &a), &["`y`"]);
}

#[test]
fn graph_op_resample() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(70);
    let dims = [1, 3, 8, 12];
    let x = common::rand(&mut rng, dims.iter().product());
    let chain = [
        Shuffle::patchify(),
        Shuffle::avg_down(12, 24, 2),
        Shuffle::dup_up(24, 12, 2, true),
        Shuffle::unpatchify(),
        Shuffle::Upsample2x,
    ];
    let mut g = Graph::new();
    let mut v = g.constant_f32("x", &dims, x.clone());
    let mut want = x;
    let mut d = dims;
    for (i, op) in chain.into_iter().enumerate() {
        let [f, c, h, w] = d;
        let out = op.out_dims(f, c, h, w).unwrap();
        let y = g.persistent(&format!("y{i}"), &out, ewam::kernels::Dtype::F32);
        g.op(Resample::new(&format!("r{i}"), &v, &y, op));
        want = shuffle_cpu(op, &want, d).unwrap();
        v = y;
        d = out;
    }
    let layout = Layout {
        lists: vec![("main", vec!["main"])],
    };
    let r = resolve(ctx, &g, &layout, "test").unwrap();
    ctx.run("graph", &r.lists[0]).unwrap();
    let got = ctx.download(&r.env.t(&v).unwrap()).unwrap();
    let rep = TOLERANCE.compare(&got, &want);
    assert!(rep.ok, "graph resample chain: {rep}");
    eprintln!("graph resample chain -> {d:?}: {rep}");
}

/// A clamped shuffle keeps NaN as NaN (torch.clamp, `f32::clamp`), so a
/// non-finite decode is not hidden as in-range pixels; infinities clamp.
#[test]
fn clamp_keeps_nan_and_clamps_infinities() {
    let Some(ctx) = common::ctx() else { return };
    let op = Shuffle::unpatchify();
    let dims = [1, 12, 1, 2];
    let mut x: Vec<f32> = (0..24).map(|i| i as f32 * 0.25 - 3.0).collect();
    x[0] = f32::NAN;
    x[5] = f32::INFINITY;
    x[7] = f32::NEG_INFINITY;
    let out = op.out_dims(1, 12, 1, 2).unwrap();
    let xb = ctx.upload_f32("x", &dims, &x).unwrap();
    let yb = ctx.upload_f32("y", &out, &[0.0; 24]).unwrap();
    let a = ShuffleArgs {
        label: "test",
        x: &xb,
        y: &yb,
        frames: 1,
        channels: 12,
        h: 1,
        w: 2,
        op,
        clamp: Some((-1.0, 1.0)),
    };
    ctx.run("shuffle", &[shuffle_gpu(ctx, &a).unwrap()])
        .unwrap();
    let got = ctx.download(&yb).unwrap();
    let want = shuffle_clamp_cpu(op, Some((-1.0, 1.0)), &x, dims).unwrap();
    assert_eq!(want.iter().filter(|v| v.is_nan()).count(), 1);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
            "y[{i}]: GPU {g} vs CPU {w}"
        );
    }
    assert!(got.contains(&1.0) && got.contains(&-1.0));
}
