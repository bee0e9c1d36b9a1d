//! Row norms on the adapter against their f64 CPU references: widths around
//! the workgroup size (1, WG - 1, WG + 1, a large non-power-of-two), odd row
//! counts, f32/f16/bf16 weights, dense and grouped row maps, rows with a
//! large mean, and the block and head forms of the modulation.

mod common;

use common::expect_err;

use ewam::kernels::norm::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::tensor::quantize;
use ewam::Context;

const SENTINEL: f32 = -777.0;
const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::BF16];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    /// Block form: chunk pair (shift, scale) = (`shift_chunk`, `shift_chunk + 1`).
    ModBlock {
        shift_chunk: usize,
    },
    ModHead,
    Affine,
    Rms,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    m: usize,
    n: usize,
    dt: Dtype,
    grouped: bool,
    /// Added to every x (rows with a large mean relative to their spread).
    offset: f32,
    /// Threads per row (None: the adapter's choice).
    threads: Option<u32>,
}

/// Row maps of a case: x rows 1..1+3 of every 5-row block (ld = n + 2),
/// y rows 2..2+4 of every 6-row block (ld = n + 1).
fn maps(c: &Case) -> (RowMap, RowMap) {
    if c.grouped {
        (
            RowMap::grouped(c.n + 2, 3, 5, 1),
            RowMap::grouped(c.n + 1, 4, 6, 2),
        )
    } else {
        (RowMap::dense(c.n), RowMap::dense(c.n))
    }
}

/// Run one case and compare the whole output buffer (sentinels included)
/// against the reference; returns the worst absolute error.
fn check(ctx: &Context, seed: u64, kind: Kind, c: Case) -> f32 {
    let mut rng = SplitMix64::new(seed);
    let (m, n) = (c.m, c.n);
    let eps = 1e-6;
    let (xmap, ymap) = maps(&c);
    let x: Vec<f32> = common::rand(&mut rng, xmap.extent(m, n))
        .iter()
        .map(|v| v + c.offset)
        .collect();
    let y0 = vec![SENTINEL; ymap.extent(m, n)];
    let slots_n = 3;
    let dim = n;
    let (chunks, table_ld) = match kind {
        Kind::ModBlock { .. } => (6, 6 * dim),
        _ => (2, dim),
    };
    let mw = quantize(&common::rand(&mut rng, chunks * dim), c.dt);
    let table = common::rand(&mut rng, slots_n * table_ld);
    let slots: Vec<u32> = (0..m).map(|_| rng.below(slots_n) as u32).collect();
    let w = quantize(&common::rand(&mut rng, n), c.dt);
    let b = quantize(&common::rand(&mut rng, n), c.dt);

    let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
    let yt = ctx.upload_f32("y", &[y0.len()], &y0).unwrap();
    let mwt = ctx
        .upload("modulation", &[1, chunks, dim], c.dt, &mw)
        .unwrap();
    let tt = ctx.upload_f32("e0", &[slots_n, table_ld], &table).unwrap();
    let st = ctx.upload_u32("slots", &[m], &slots).unwrap();
    let wt = ctx.upload("w", &[n], c.dt, &w).unwrap();
    let bt = ctx.upload("b", &[n], c.dt, &b).unwrap();

    let mut a = NormArgs::new("test", &xt, &yt, m, n, eps);
    a.threads = c.threads;
    a.x_rows = xmap;
    a.y_rows = ymap;
    let md = match kind {
        Kind::ModBlock { shift_chunk } => Modulation::block(&mwt, &tt, &st, dim, shift_chunk),
        _ => Modulation::head(&mwt, &tt, &st, dim),
    };
    let d = match kind {
        Kind::ModBlock { .. } | Kind::ModHead => layernorm_mod_gpu(ctx, &a, &md),
        Kind::Affine => layernorm_affine_gpu(ctx, &a, &wt, &bt),
        Kind::Rms => rmsnorm_gpu(ctx, &a, &wt),
    }
    .unwrap_or_else(|e| panic!("{kind:?} {c:?}: {e}"));
    ctx.run("norm test", &[d]).unwrap();
    let got = ctx.download(&yt).unwrap();

    let mut want = y0.clone();
    let mdc = ModulationCpu {
        weight: &mw,
        weight_scale: md.weight_scale,
        weight_shift: md.weight_shift,
        table: &table,
        table_ld: md.table_ld,
        table_scale: md.table_scale,
        table_shift: md.table_shift,
        slots: &slots,
    };
    match kind {
        Kind::ModBlock { .. } | Kind::ModHead => {
            layernorm_mod_cpu(&x, xmap, &mut want, ymap, m, n, eps, &mdc)
        }
        Kind::Affine => layernorm_affine_cpu(&x, xmap, &mut want, ymap, m, n, eps, &w, &b),
        Kind::Rms => rmsnorm_cpu(&x, xmap, &mut want, ymap, m, n, eps, &w),
    }
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "{kind:?} {c:?}: {r}");
    r.worst_abs
}

/// Widths 1, threads - 1, threads + 1 for 8 and 128 threads per row, and
/// large non-powers of two; row counts 1, odd and above the workgroup size.
fn sweep() -> Vec<(usize, usize)> {
    let ns = [1, 5, 7, 9, 127, 129, 1000, 3072];
    let ms = [1, 3, 17, 130];
    let mut v = Vec::new();
    for (i, &n) in ns.iter().enumerate() {
        for (j, &m) in ms.iter().enumerate() {
            // Keep llvmpipe time down: the widest rows only with few rows.
            if n * m <= 140_000 || (i + j) % 2 == 0 {
                v.push((m, n));
            }
        }
    }
    v
}

fn run_kind(ctx: &Context, kind: Kind, seed0: u64) {
    let mut worst = 0.0f32;
    let mut count = 0;
    for (i, (m, n)) in sweep().into_iter().enumerate() {
        for grouped in [false, true] {
            let c = Case {
                m,
                n,
                dt: DTYPES[(i + grouped as usize) % 3],
                grouped,
                offset: 0.0,
                // Every thread count explicitly, and the adapter's choice.
                threads: [
                    None,
                    Some(THREAD_CHOICES[0]),
                    Some(THREAD_CHOICES[1]),
                    Some(THREAD_CHOICES[2]),
                ][(i + grouped as usize) % 4],
            };
            worst = worst.max(check(ctx, seed0 + 2 * i as u64 + grouped as u64, kind, c));
            count += 1;
        }
    }
    eprintln!("{kind:?}: {count} cases pass, worst abs error {worst:.2e}");
}

#[test]
fn layernorm_mod_block_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    run_kind(ctx, Kind::ModBlock { shift_chunk: 0 }, 1000);
    // The FFN pair (m3 shift, m4 scale) reads other chunks of the same tensors.
    for (i, dt) in DTYPES.into_iter().enumerate() {
        let c = Case {
            m: 21,
            n: 64,
            dt,
            grouped: true,
            offset: 0.0,
            threads: None,
        };
        check(ctx, 1500 + i as u64, Kind::ModBlock { shift_chunk: 3 }, c);
    }
}

#[test]
fn layernorm_mod_head_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    run_kind(ctx, Kind::ModHead, 2000);
}

#[test]
fn layernorm_affine_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    run_kind(ctx, Kind::Affine, 3000);
}

#[test]
fn rmsnorm_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    run_kind(ctx, Kind::Rms, 4000);
}

/// Guards the variance against `E[x^2] - mean^2` cancellation: on rows with
/// a mean of 30 and spread 0.58 that formula is off by 4e-4 in the output
/// (20x the tolerance; checked by swapping it into the shader), Welford by 7e-6.
#[test]
fn layernorm_rows_with_a_large_mean() {
    let Some(ctx) = common::ctx() else { return };
    for (i, kind) in [Kind::ModBlock { shift_chunk: 0 }, Kind::Affine, Kind::Rms]
        .into_iter()
        .enumerate()
    {
        for (j, n) in [129, 3072].into_iter().enumerate() {
            let c = Case {
                m: 9,
                n,
                dt: DTYPES[(i + j) % 3],
                grouped: j == 1,
                offset: 30.0,
                threads: None,
            };
            let worst = check(ctx, 5000 + (3 * i + j) as u64, kind, c);
            eprintln!("{kind:?} n={n}, mean 30: worst abs error {worst:.2e}");
        }
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn norms_reject_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[4, 8], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[4, 8], Dtype::F32).unwrap();
    let xh = ctx.zeros("xh", &[4, 8], Dtype::F16).unwrap();
    let small_y = ctx.zeros("small_y", &[3, 8], Dtype::F32).unwrap();
    let w = ctx.zeros("w", &[8], Dtype::BF16).unwrap();
    let w7 = ctx.zeros("w7", &[7], Dtype::F32).unwrap();
    let wu = ctx.zeros("wu", &[8], Dtype::U32).unwrap();
    let mw = ctx.zeros("mw", &[1, 6, 8], Dtype::F16).unwrap();
    let e0 = ctx.zeros("e0", &[2, 48], Dtype::F32).unwrap();
    let e0_narrow = ctx.zeros("e0n", &[2, 8], Dtype::F32).unwrap();
    let slots = ctx.zeros("slots", &[4], Dtype::U32).unwrap();
    let slots_f = ctx.zeros("slots_f", &[4], Dtype::F32).unwrap();
    let few_slots = ctx.zeros("few", &[2], Dtype::U32).unwrap();

    let a = NormArgs::new("bad", &xh, &y, 4, 8, 1e-6);
    expect_err(rmsnorm_gpu(ctx, &a, &w), &["rmsnorm `bad`", "`x`", "f16"]);
    let a = NormArgs::new("short", &x, &small_y, 4, 8, 1e-6);
    expect_err(
        layernorm_affine_gpu(ctx, &a, &w, &w),
        &["layernorm_affine `short`", "`y`", "at least 32"],
    );
    let a = NormArgs::new("w", &x, &y, 4, 8, 1e-6);
    expect_err(rmsnorm_gpu(ctx, &a, &w7), &["rmsnorm `w`", "`w`", "[8]"]);
    expect_err(rmsnorm_gpu(ctx, &a, &wu), &["`w`", "u32"]);
    expect_err(layernorm_affine_gpu(ctx, &a, &w, &w7), &["`b`"]);
    let a = NormArgs::new("eps", &x, &y, 4, 8, -1.0);
    expect_err(rmsnorm_gpu(ctx, &a, &w), &["`eps`"]);
    let mut a = NormArgs::new("map", &x, &y, 4, 8, 1e-6);
    a.x_rows = RowMap::grouped(4, 2, 2, 0);
    expect_err(rmsnorm_gpu(ctx, &a, &w), &["`x_rows.ld`"]);
    a.x_rows = RowMap::grouped(8, 0, 2, 0);
    expect_err(rmsnorm_gpu(ctx, &a, &w), &["`x_rows.group`"]);
    let a = NormArgs::new("mod", &x, &y, 4, 8, 1e-6);
    expect_err(
        layernorm_mod_gpu(ctx, &a, &Modulation::block(&mw, &e0, &slots_f, 8, 0)),
        &["layernorm_mod `mod`", "`modulation.slots`", "f32"],
    );
    expect_err(
        layernorm_mod_gpu(ctx, &a, &Modulation::block(&mw, &e0, &few_slots, 8, 0)),
        &["`modulation.slots`", "at least 4"],
    );
    expect_err(
        layernorm_mod_gpu(ctx, &a, &Modulation::block(&mw, &e0, &slots, 8, 5)),
        &["`modulation.weight`"],
    );
    let mut md = Modulation::block(&mw, &e0_narrow, &slots, 8, 0);
    md.table_ld = 8;
    expect_err(
        layernorm_mod_gpu(ctx, &a, &md),
        &["`modulation.table_scale`", "table_ld 8"],
    );
    // Reading and writing one buffer through two bindings is a wgpu usage
    // conflict; the launcher says so instead of failing at submit.
    let a = NormArgs::new("alias", &x, &x, 4, 8, 1e-6);
    expect_err(
        rmsnorm_gpu(ctx, &a, &w),
        &[
            "rmsnorm `alias`",
            "`x`",
            "shares a buffer with the output `y`",
        ],
    );
}
