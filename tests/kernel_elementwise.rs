//! SiLU, axpby and copy_rows on the adapter against their CPU references:
//! lengths around the workgroup size, element offsets, inputs that share the
//! output's buffer (in place and disjoint), f32/f16/bf16 copy sources and
//! the action stream's row maps (state and broadcast register rows).

mod common;

use common::expect_err;

use ewam::kernels::elementwise::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::tensor::quantize;

const SENTINEL: f32 = -777.0;

fn lengths() -> Vec<usize> {
    let wg = WG as usize;
    vec![1, wg - 1, wg + 1, 1000, 40_007]
}

#[test]
fn silu_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(1);
    let mut worst = 0.0f32;
    for (i, n) in lengths().into_iter().enumerate() {
        for in_place in [false, true] {
            let (xo, yo) = (3 + i, if in_place { 3 + i } else { 5 });
            let mut x = rng.uniform_f32(n + 9, -12.0, 12.0);
            // Saturated tails: e^100 overflows f32, SiLU(-100) must be -0, not NaN.
            x[xo] = -100.0;
            if n > 2 {
                x[xo + 1] = 100.0;
                x[xo + 2] = -88.5;
            }
            let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
            let y0 = vec![SENTINEL; n + 7];
            let yt = if in_place {
                xt.clone()
            } else {
                ctx.upload_f32("y", &[y0.len()], &y0).unwrap()
            };
            let a = SiluArgs {
                label: "test",
                x: &xt,
                x_offset: xo,
                y: &yt,
                y_offset: yo,
                n,
            };
            ctx.run("silu", &[silu_gpu(ctx, &a).unwrap()]).unwrap();
            let got = ctx.download(&yt).unwrap();
            let mut want = if in_place { x.clone() } else { y0 };
            silu_cpu(&x[xo..xo + n], &mut want[yo..yo + n]);
            let r = TOLERANCE.compare(&got, &want);
            assert!(r.ok, "silu n={n} in_place={in_place}: {r}");
            assert!(!got.iter().any(|v| v.is_nan()), "silu produced NaN");
            worst = worst.max(r.worst_abs);
        }
    }
    eprintln!("silu: all lengths pass, worst abs error {worst:.2e}");
}

/// How the inputs of an axpby case sit relative to the output.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Layout {
    /// Three buffers.
    Separate,
    /// `y = a x1 + b y` in place (the VL input `(q + z) / 2` into z).
    InPlaceX2,
    /// `y = a y + b x2` in place.
    InPlaceX1,
    /// x1 and x2 elsewhere in y's buffer, disjoint from y.
    SameBufferDisjoint,
}

#[test]
fn axpby_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(2);
    let mut worst = 0.0f32;
    let layouts = [
        Layout::Separate,
        Layout::InPlaceX2,
        Layout::InPlaceX1,
        Layout::SameBufferDisjoint,
    ];
    for (i, n) in lengths().into_iter().enumerate() {
        for (j, &layout) in layouts.iter().enumerate() {
            let (ca, cb) = if (i + j) % 2 == 0 {
                (0.5, 0.5)
            } else {
                (
                    rng.uniform_f32(1, -2.0, 2.0)[0],
                    rng.uniform_f32(1, -2.0, 2.0)[0],
                )
            };
            // One buffer of 3 regions [x1 | x2 | y] plus slack, or three.
            let len = 3 * n + 10;
            let buf = common::rand(&mut rng, len);
            let (o1, o2, oy) = (1, n + 4, 2 * n + 7);
            let main = ctx.upload_f32("buf", &[len], &buf).unwrap();
            let other1 = ctx.upload_f32("x1", &[len], &buf).unwrap();
            let other2 = ctx.upload_f32("x2", &[len], &buf).unwrap();
            let (x1t, x1o, x2t, x2o) = match layout {
                Layout::Separate => (&other1, o1, &other2, o2),
                Layout::InPlaceX2 => (&other1, o1, &main, oy),
                Layout::InPlaceX1 => (&main, oy, &other2, o2),
                Layout::SameBufferDisjoint => (&main, o1, &main, o2),
            };
            let a = AxpbyArgs {
                label: "test",
                a: ca,
                x1: x1t,
                x1_offset: x1o,
                b: cb,
                x2: x2t,
                x2_offset: x2o,
                y: &main,
                y_offset: oy,
                n,
            };
            let d = axpby_gpu(ctx, &a).unwrap_or_else(|e| panic!("{layout:?} n={n}: {e}"));
            ctx.run("axpby", &[d]).unwrap();
            let got = ctx.download(&main).unwrap();
            let mut want = buf.clone();
            let (u, v) = (buf[x1o..x1o + n].to_vec(), buf[x2o..x2o + n].to_vec());
            axpby_cpu(ca, &u, cb, &v, &mut want[oy..oy + n]);
            let r = TOLERANCE.compare(&got, &want);
            assert!(r.ok, "axpby {layout:?} n={n} a={ca} b={cb}: {r}");
            worst = worst.max(r.worst_abs);
        }
    }
    eprintln!("axpby: all lengths and layouts pass, worst abs error {worst:.2e}");
}

/// The action stream: per sample 1 state row, 16 chunk rows, 4 register
/// rows (21 in all). State rows come from a dense `[B, dim]` matrix; the
/// registers `[4, dim]` weight is broadcast to every sample (group stride 0).
#[test]
fn copy_rows_assembles_the_action_stream() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(3);
    let (tokens, regs) = (21, 4);
    for (i, &dim) in [1, 63, 65, 1000].iter().enumerate() {
        for (j, &batch) in [1, 3].iter().enumerate() {
            let dt = [Dtype::F32, Dtype::F16, Dtype::BF16][(i + j) % 3];
            let ld = dim + 3;
            let stream0 = vec![SENTINEL; batch * tokens * ld];
            let stream = ctx
                .upload_f32("action.x", &[stream0.len()], &stream0)
                .unwrap();
            let state = common::rand(&mut rng, batch * dim);
            let registers = quantize(&common::rand(&mut rng, regs * dim), dt);
            let st = ctx.upload_f32("state_emb", &[batch, dim], &state).unwrap();
            let rt = ctx
                .upload("registers", &[regs, dim], dt, &registers)
                .unwrap();
            let state_rows = RowMap::grouped(ld, 1, tokens, 0);
            let reg_src = RowMap::grouped(dim, regs, 0, 0);
            let reg_dst = RowMap::grouped(ld, regs, tokens, tokens - regs);
            let d1 = copy_rows_gpu(
                ctx,
                &CopyRowsArgs {
                    label: "state",
                    src: &st,
                    src_rows: RowMap::dense(dim),
                    dst: &stream,
                    dst_rows: state_rows,
                    m: batch,
                    cols: dim,
                },
            )
            .unwrap();
            let d2 = copy_rows_gpu(
                ctx,
                &CopyRowsArgs {
                    label: "registers",
                    src: &rt,
                    src_rows: reg_src,
                    dst: &stream,
                    dst_rows: reg_dst,
                    m: batch * regs,
                    cols: dim,
                },
            )
            .unwrap();
            ctx.run("copy_rows", &[d1, d2]).unwrap();
            let got = ctx.download(&stream).unwrap();
            let mut want = stream0.clone();
            copy_rows_cpu(
                &state,
                RowMap::dense(dim),
                &mut want,
                state_rows,
                batch,
                dim,
            );
            copy_rows_cpu(&registers, reg_src, &mut want, reg_dst, batch * regs, dim);
            let r = COPY_TOLERANCE.compare(&got, &want);
            assert!(r.ok, "copy_rows dim={dim} batch={batch} {dt}: {r}");
        }
    }
}

/// Rows moved inside one buffer (read through the destination binding).
#[test]
fn copy_rows_within_one_buffer() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(4);
    for (m, cols) in [(1, 5), (7, 65), (20, 130)] {
        let ld = cols + 1;
        // Rows 0..m are the source; the destination is every other row after them.
        let len = (3 * m + 2) * ld;
        let buf = common::rand(&mut rng, len);
        let t = ctx.upload_f32("stream", &[len], &buf).unwrap();
        let src_rows = RowMap::dense(ld);
        let dst_rows = RowMap::grouped(ld, 1, 2, m + 1);
        let d = copy_rows_gpu(
            ctx,
            &CopyRowsArgs {
                label: "move",
                src: &t,
                src_rows,
                dst: &t,
                dst_rows,
                m,
                cols,
            },
        )
        .unwrap();
        ctx.run("copy_rows", &[d]).unwrap();
        let got = ctx.download(&t).unwrap();
        let mut want = buf.clone();
        copy_rows_cpu(&buf, src_rows, &mut want, dst_rows, m, cols);
        let r = COPY_TOLERANCE.compare(&got, &want);
        assert!(r.ok, "copy_rows in one buffer m={m} cols={cols}: {r}");
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn elementwise_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[64], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[64], Dtype::F32).unwrap();
    let xh = ctx.zeros("xh", &[64], Dtype::F16).unwrap();
    let su = ctx.zeros("su", &[64], Dtype::U32).unwrap();
    let s = SiluArgs {
        label: "bad",
        x: &x,
        x_offset: 10,
        y: &y,
        y_offset: 0,
        n: 60,
    };
    expect_err(silu_gpu(ctx, &s), &["silu `bad`", "`x`", "at least 70"]);
    let mut s2 = s;
    s2.x = &xh;
    expect_err(silu_gpu(ctx, &s2), &["`x`", "f16"]);
    // Shifted in place would race: x[i + 1] is written by thread i + 1.
    let s3 = SiluArgs {
        label: "shift",
        x: &x,
        x_offset: 1,
        y: &x,
        y_offset: 0,
        n: 32,
    };
    expect_err(
        silu_gpu(ctx, &s3),
        &["silu `shift`", "`x`", "partially overlaps"],
    );
    let a = AxpbyArgs {
        label: "bad",
        a: f32::NAN,
        x1: &x,
        x1_offset: 0,
        b: 1.0,
        x2: &x,
        x2_offset: 0,
        y: &y,
        y_offset: 0,
        n: 64,
    };
    expect_err(axpby_gpu(ctx, &a), &["axpby `bad`", "`a, b`"]);
    let mut a2 = a;
    a2.a = 1.0;
    a2.y_offset = 1;
    expect_err(axpby_gpu(ctx, &a2), &["`y`", "at least 65"]);
    let c = CopyRowsArgs {
        label: "bad",
        src: &su,
        src_rows: RowMap::dense(8),
        dst: &y,
        dst_rows: RowMap::dense(8),
        m: 8,
        cols: 8,
    };
    expect_err(copy_rows_gpu(ctx, &c), &["copy_rows `bad`", "`src`", "u32"]);
    let mut c2 = c;
    c2.src = &x;
    c2.m = 9;
    expect_err(copy_rows_gpu(ctx, &c2), &["`src`", "at least 72"]);
    let mut c3 = c;
    c3.src = &x;
    c3.dst_rows = RowMap::grouped(8, 2, 1, 0);
    c3.m = 4;
    expect_err(copy_rows_gpu(ctx, &c3), &["`dst_rows`", "overlap"]);
    let mut c4 = c;
    c4.src = &y;
    c4.m = 4;
    c4.dst_rows = RowMap::grouped(8, 4, 4, 2);
    expect_err(
        copy_rows_gpu(ctx, &c4),
        &["`src`", "overlap destination rows"],
    );
}
