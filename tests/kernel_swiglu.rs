//! SwiGLU (`y = SiLU(gate) * up`, gate and up the two halves of each x row)
//! on the adapter against `swiglu_cpu`: widths around the workgroup size and
//! large non-multiples, row counts 1, odd and large, saturated gates
//! (|g| = 100, where e^-g overflows), x and y bound at element offsets, the
//! output's neighbours untouched, and bad launches rejected by name.

mod common;

use common::expect_err;

use ewam::kernels::elementwise::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, Tensor};
use ewam::Context;

const SENTINEL: f32 = -777.0;

/// One case: x `[m, 2n]` at element `x_lead` of its buffer, y `[m, n]` at
/// element `y_lead` of a buffer with sentinels around it. Returns the
/// report line.
fn check(ctx: &Context, seed: u64, m: usize, n: usize, x_lead: usize, y_lead: usize) -> String {
    let mut rng = SplitMix64::new(seed);
    let mut x = vec![0.0f32; x_lead];
    for _ in 0..m {
        x.extend(rng.uniform_f32(n, -12.0, 12.0));
        x.extend(common::rand(&mut rng, n));
    }
    // Saturated gates: SiLU(-100) * u must be -0 * u, not NaN; SiLU(100) = 100.
    x[x_lead] = -100.0;
    if n > 1 {
        x[x_lead + 1] = 100.0;
    }
    let y0 = vec![SENTINEL; y_lead + m * n + 5];
    let xb = ctx.upload_f32("x.buf", &[x.len()], &x).unwrap();
    let xt: Tensor = xb.slice(x_lead, &[m, 2 * n], "x").unwrap();
    let yb = ctx.upload_f32("y.buf", &[y0.len()], &y0).unwrap();
    let yt = yb.slice(y_lead, &[m, n], "y").unwrap();
    let a = SwigluArgs {
        label: "test",
        x: &xt,
        y: &yt,
        m,
        n,
    };
    let d = swiglu_gpu(ctx, &a).unwrap_or_else(|e| panic!("m={m} n={n}: {e}"));
    ctx.run("swiglu", &[d]).unwrap();
    let got = ctx.download(&yb).unwrap();
    let mut want = y0.clone();
    swiglu_cpu(&x[x_lead..], &mut want[y_lead..y_lead + m * n], m, n);
    let r = SWIGLU_TOLERANCE.compare(&got, &want);
    assert!(
        r.ok,
        "swiglu m={m} n={n} (x at {x_lead}, y at {y_lead}): {r}"
    );
    assert!(!got.iter().any(|v| v.is_nan()), "swiglu produced NaN");
    let (row, col) = (
        r.worst_index.saturating_sub(y_lead) / n,
        r.worst_index.saturating_sub(y_lead) % n,
    );
    format!(
        "m={m} n={n}: worst abs {:.2e} rel {:.2e} at index {} (row {row}, col {col})",
        r.worst_abs, r.worst_rel, r.worst_index
    )
}

#[test]
fn swiglu_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    let ns = [1, wg - 1, wg + 1, 1000, 2731];
    let ms = [1, 3, 17, 130];
    let mut seed = 1;
    for (i, &n) in ns.iter().enumerate() {
        for (j, &m) in ms.iter().enumerate() {
            if m * n > 200_000 && (i + j) % 2 == 1 {
                continue;
            }
            // Offsets: none, and odd element offsets inside the binding.
            let (xl, yl) = if (i + j) % 2 == 0 { (0, 0) } else { (3, 5) };
            seed += 1;
            let line = check(ctx, seed, m, n, xl, yl);
            eprintln!("swiglu {line}");
        }
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn swiglu_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[4, 16], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[4, 8], Dtype::F32).unwrap();
    let xh = ctx.zeros("xh", &[4, 16], Dtype::F16).unwrap();
    let short = ctx.zeros("short", &[4, 15], Dtype::F32).unwrap();
    let a = SwigluArgs {
        label: "bad",
        x: &x,
        y: &y,
        m: 4,
        n: 8,
    };
    swiglu_gpu(ctx, &a).unwrap();
    let mut b = a;
    b.x = &short;
    expect_err(swiglu_gpu(ctx, &b), &["swiglu `bad`", "`x`", "at least 64"]);
    let mut b = a;
    b.x = &xh;
    expect_err(swiglu_gpu(ctx, &b), &["`x`", "f16", "expected f32"]);
    let mut b = a;
    b.m = 5;
    expect_err(swiglu_gpu(ctx, &b), &["`x`", "at least 80"]);
    let mut b = a;
    b.n = 0;
    expect_err(swiglu_gpu(ctx, &b), &["`n`", "> 0"]);
    let mut b = a;
    b.y = &x;
    expect_err(swiglu_gpu(ctx, &b), &["`x`", "shares a buffer", "`y`"]);
    let mut b = a;
    b.m = usize::MAX / 2;
    expect_err(swiglu_gpu(ctx, &b), &["`m * n`", "overflows"]);
}
