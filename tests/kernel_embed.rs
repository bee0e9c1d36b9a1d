//! The time embedding on the adapter against the f64 reference over t in
//! [0, 1000]: the endpoints, the flow schedules' timesteps, a dense random
//! sweep and values just off integers, with the paper's freq_dim 256 and
//! small odd widths. The tolerance (1e-6 absolute) is the accuracy claim.

mod common;

use common::expect_err;

use ewam::kernels::embed::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::Context;

const SENTINEL: f32 = -777.0;

/// Run the kernel for `t` and compare with the f64 reference; returns the
/// worst absolute error. The output buffer has one sentinel row past the end.
fn check(ctx: &Context, t: &[f64], freq_dim: usize) -> f32 {
    let m = t.len();
    let tt = ctx.upload_f32("t", &[m, 3], &time_pieces(t)).unwrap();
    let ft = ctx
        .upload_f32("freqs", &[freq_dim / 2, 3], &freq_pieces(freq_dim))
        .unwrap();
    let y0 = vec![SENTINEL; (m + 1) * freq_dim];
    let yt = ctx.upload_f32("emb", &[m + 1, freq_dim], &y0).unwrap();
    let a = TimestepEmbeddingArgs {
        label: "test",
        times: &tt,
        freqs: &ft,
        out: &yt,
        m,
        freq_dim,
    };
    let d = timestep_embedding_gpu(ctx, &a).unwrap_or_else(|e| panic!("freq_dim {freq_dim}: {e}"));
    ctx.run("embed test", &[d]).unwrap();
    let got = ctx.download(&yt).unwrap();
    let mut want = timestep_embedding_cpu(t, freq_dim);
    want.extend(std::iter::repeat_n(SENTINEL, freq_dim));
    let r = TOLERANCE.compare(&got, &want);
    let (row, col) = (r.worst_index / freq_dim, r.worst_index % freq_dim);
    assert!(
        r.ok,
        "freq_dim {freq_dim}: {r} (t = {}, column {col})",
        t.get(row).copied().unwrap_or(f64::NAN)
    );
    r.worst_abs
}

/// The SPEC section 7 schedule's timesteps 1000 sigma_j for N steps.
fn schedule(n: usize, shift: f64) -> Vec<f64> {
    (0..=n)
        .map(|j| {
            let u = 1.0 - j as f64 / n as f64;
            1000.0 * shift * u / (1.0 + (shift - 1.0) * u)
        })
        .collect()
}

fn times(rng: &mut SplitMix64) -> Vec<f64> {
    let mut t = vec![0.0, 1.0, 500.0, T_MAX, T_MAX - 1e-4, 0.5, 1e-3];
    for n in [4, 10, 50] {
        t.extend(schedule(n, 5.0));
        t.extend(schedule(n, 1.0));
    }
    // Dense random sweep over the whole range, and values just off integers
    // (where a phase reduction that rounds t first would show).
    t.extend((0..200).map(|_| T_MAX * rng.uniform()));
    t.extend((0..40).map(|i| (25 * i) as f64 + (rng.uniform() - 0.5) * 1e-3));
    t
}

#[test]
fn timestep_embedding_is_f64_accurate_over_0_to_1000() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(17);
    let t = times(&mut rng);
    let worst = check(ctx, &t, 256);
    // What the tolerance guards against: the same math with an f32 phase.
    let half = 128;
    let mut naive = 0.0f64;
    for &tv in &t {
        for j in 0..half {
            let phi32 = tv as f32 * freq(j, half) as f32;
            naive = naive.max(((phi32 as f64).cos() - (tv * freq(j, half)).cos()).abs());
        }
    }
    eprintln!(
        "freq_dim 256, {} timesteps in [0, 1000]: worst abs error {worst:.2e} (an f32 phase: {naive:.2e})",
        t.len()
    );
    assert!(
        naive as f32 > 10.0 * TOLERANCE.atol,
        "the sweep should defeat an f32 phase"
    );
}

#[test]
fn timestep_embedding_small_widths() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(5);
    // 2 (one frequency), 6 and 130 (odd half), 66 (one workgroup + 1 pair).
    for freq_dim in [2, 6, 66, 130] {
        for m in [1, 3, 65] {
            let t: Vec<f64> = (0..m).map(|_| T_MAX * rng.uniform()).collect();
            check(ctx, &t, freq_dim);
        }
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn timestep_embedding_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let t = ctx.zeros("t", &[4, 3], Dtype::F32).unwrap();
    let t2 = ctx.zeros("t2", &[4, 2], Dtype::F32).unwrap();
    let f = ctx.zeros("f", &[8, 3], Dtype::F32).unwrap();
    let fh = ctx.zeros("fh", &[8, 3], Dtype::F16).unwrap();
    let y = ctx.zeros("y", &[4, 16], Dtype::F32).unwrap();
    let y_small = ctx.zeros("ys", &[3, 16], Dtype::F32).unwrap();
    let base = TimestepEmbeddingArgs {
        label: "bad",
        times: &t,
        freqs: &f,
        out: &y,
        m: 4,
        freq_dim: 16,
    };
    let mut a = base;
    a.freq_dim = 15;
    expect_err(
        timestep_embedding_gpu(ctx, &a),
        &["timestep_embedding `bad`", "`freq_dim`"],
    );
    let mut a = base;
    a.times = &t2;
    expect_err(timestep_embedding_gpu(ctx, &a), &["`times`", "[4, 3]"]);
    let mut a = base;
    a.freqs = &fh;
    expect_err(timestep_embedding_gpu(ctx, &a), &["`freqs`", "f16"]);
    let mut a = base;
    a.freq_dim = 32;
    expect_err(timestep_embedding_gpu(ctx, &a), &["`freqs`", "[16, 3]"]);
    let mut a = base;
    a.out = &y_small;
    expect_err(timestep_embedding_gpu(ctx, &a), &["`out`", "at least 64"]);
}
