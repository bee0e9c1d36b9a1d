//! GEMM on the adapter against `gemm_cpu`: every strategy explicitly, shapes
//! around the tile edges, f32/f16/bf16 weights, every epilogue, row maps, and
//! weights split across bindings.

mod common;

use common::gemm::{check, Case};

use common::expect_err;

use ewam::kernels::gemm::*;
use ewam::kernels::gpu::subgroup_available;
use ewam::kernels::{Dtype, Gpu, Tensor};
use ewam::Context;

fn strategies(ctx: &Context) -> Vec<(String, Strategy)> {
    let mut v: Vec<(String, Strategy)> = TILES
        .iter()
        .map(|(n, t)| (format!("tile {n}"), Strategy::Tile(*t)))
        .collect();
    v.push((
        "tile t64x64 scalar".into(),
        Strategy::TileScalar(TILES[0].1),
    ));
    v.push((
        "tile t16x128 scalar".into(),
        Strategy::TileScalar(TILES[1].1),
    ));
    if subgroup_available(ctx) {
        v.push(("subgroup".into(), Strategy::Subgroup));
    } else {
        eprintln!("adapter lacks subgroups of >= 8 lanes: Strategy::Subgroup not tested here");
    }
    v.push(("auto".into(), Strategy::Auto));
    v
}

/// Shapes around each strategy's tile edges: 1, tile - 1, tile + 1 and a large
/// non-power-of-two, in both M and N; K below, at and off the K-step.
fn edge_shapes(bm: usize, bn: usize, k_unit: usize) -> Vec<(usize, usize, usize)> {
    let ks = [k_unit, 3 * k_unit, 40 * k_unit + k_unit];
    let ms = [1, bm - 1, bm + 1, 133];
    let ns = [1, bn - 1, bn + 1, 301];
    let mut v = Vec::new();
    for (i, &m) in ms.iter().enumerate() {
        for (j, &n) in ns.iter().enumerate() {
            v.push((m, n, ks[(i + j) % ks.len()]));
        }
    }
    v
}

#[test]
fn gemm_matches_cpu_for_every_strategy_shape_and_dtype() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 100;
    for (name, s) in strategies(ctx) {
        let (bm, bn, k_unit) = match s {
            Strategy::Tile(t) => (t.bm() as usize, t.bn() as usize, 8),
            // Scalar loads: K need not be a multiple of anything.
            Strategy::TileScalar(t) => (t.bm() as usize, t.bn() as usize, 7),
            Strategy::Subgroup => (8, 2 * SUBGROUP_WG as usize, 8),
            Strategy::Auto => (16, 64, 8),
            Strategy::Coop(_) => unreachable!("tests/kernel_gemm_coop.rs covers the matrix units"),
        };
        let mut worst = String::new();
        for (i, (m, n, k)) in edge_shapes(bm, bn, k_unit).into_iter().enumerate() {
            let dt = [Dtype::F32, Dtype::F16, Dtype::BF16][i % 3];
            seed += 1;
            worst = check(ctx, seed, Case::plain(m, n, k, dt), s, None);
        }
        eprintln!("{name}: all edge shapes pass (last: {worst})");
    }
}

#[test]
fn gemm_epilogues_and_row_maps() {
    let Some(ctx) = common::ctx() else { return };
    let mut seed = 500;
    let epilogues = [
        (true, Activation::None, Output::Store, false),
        (true, Activation::Gelu, Output::Store, false),
        (true, Activation::Silu, Output::Store, false),
        (false, Activation::None, Output::Residual, false),
        (true, Activation::None, Output::Gated, true),
        (true, Activation::None, Output::Gated, false),
        (true, Activation::Gelu, Output::Residual, false),
    ];
    for (name, s) in strategies(ctx) {
        for (i, &(bias, act, out, gate_weight)) in epilogues.iter().enumerate() {
            for grouped in [false, true] {
                let dt = [Dtype::F32, Dtype::BF16, Dtype::F16][(i + grouped as usize) % 3];
                let k = if matches!(s, Strategy::TileScalar(_)) {
                    13
                } else {
                    24
                };
                let c = Case {
                    m: 21,
                    n: 70,
                    k,
                    dt,
                    bias,
                    act,
                    out,
                    gate_weight,
                    grouped,
                };
                seed += 1;
                check(ctx, seed, c, s, None);
            }
        }
        eprintln!("{name}: every epilogue, dense and grouped rows, pass");
    }
}

#[test]
fn gemm_splits_weights_over_the_binding_limit() {
    let Some(ctx) = common::ctx() else { return };
    // Forced small cap: several chunks, including odd K in half precision so a
    // chunk starts mid-word.
    for (i, (dt, k)) in [(Dtype::F32, 24), (Dtype::BF16, 13), (Dtype::F16, 16)]
        .into_iter()
        .enumerate()
    {
        let cap = 4096u64;
        for s in [
            Strategy::Tile(TILES[0].1),
            Strategy::TileScalar(TILES[1].1),
            Strategy::Auto,
        ] {
            check(
                ctx,
                900 + i as u64,
                Case::plain(19, 300, k, dt),
                s,
                Some(cap),
            );
        }
    }
    // The real thing: a 14336 x 3072 f32 matrix is 176 MiB, over llvmpipe's
    // 128 MiB max_storage_buffer_binding_size.
    let (n, k) = (14336, 3072);
    let limit = ctx.limits().max_storage_buffer_binding_size;
    let r = check(
        ctx,
        77,
        Case::plain(3, n, k, Dtype::F32),
        Strategy::Auto,
        None,
    );
    eprintln!(
        "{n}x{k} f32 ({} MiB, binding limit {} MiB): {r}",
        (n * k * 4) >> 20,
        limit >> 20
    );
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn gemm_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[4, 8], Dtype::F32).unwrap();
    let w = ctx.zeros("w", &[6, 8], Dtype::BF16).unwrap();
    let y = ctx.zeros("y", &[4, 6], Dtype::F32).unwrap();
    let w3 = ctx.zeros("w3", &[6, 8, 1], Dtype::F32).unwrap();
    let xh = ctx.zeros("xh", &[4, 8], Dtype::F16).unwrap();
    let small_y = ctx.zeros("small_y", &[3, 6], Dtype::F32).unwrap();
    let bad_b = ctx.zeros("b", &[5], Dtype::F32).unwrap();

    expect_err(
        gemm_gpu(ctx, &GemmArgs::new("shape", &x, &w3, &y, 4)),
        &["gemm `shape`", "`w`", "[N, K]"],
    );
    expect_err(
        gemm_gpu(ctx, &GemmArgs::new("dtype", &xh, &w, &y, 4)),
        &["`x`", "f16", "expected f32"],
    );
    expect_err(
        gemm_gpu(ctx, &GemmArgs::new("short", &x, &w, &small_y, 4)),
        &["`y`", "at least 24"],
    );
    let mut a = GemmArgs::new("bias", &x, &w, &y, 4);
    a.bias = Some(&bad_b);
    expect_err(gemm_gpu(ctx, &a), &["`bias`", "[6]"]);
    let mut a = GemmArgs::new("gate", &x, &w, &y, 4);
    a.out = Output::Gated;
    expect_err(gemm_gpu(ctx, &a), &["`gate`"]);
    let mut a = GemmArgs::new("tile", &x, &w, &y, 4);
    a.strategy = Strategy::Tile(TileConfig {
        tm: 4,
        tn: 4,
        wg_m: 64,
        wg_n: 64,
        bk: 16,
    });
    expect_err(
        gemm_gpu(ctx, &a),
        &["max_compute_invocations_per_workgroup"],
    );
    let k7: Tensor = ctx.zeros("w7", &[6, 7], Dtype::F32).unwrap();
    let x7 = ctx.zeros("x7", &[4, 7], Dtype::F32).unwrap();
    let mut a = GemmArgs::new("sg", &x7, &k7, &y, 4);
    a.strategy = Strategy::Subgroup;
    expect_err(gemm_gpu(ctx, &a), &["gemm `sg`"]);
}
