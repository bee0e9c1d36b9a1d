//! The matrix-unit GEMM (`Strategy::Coop`, cooperative matrices) against
//! `gemm_cpu`: every tile side the adapter has, shapes around the tile edges
//! (1, tile - 1, tile + 1, large non-multiples, K not a multiple of the
//! K-step), every epilogue with dense and grouped row maps, f16 weights and
//! bf16 weights converted to f16, and the errors of bad launches.
//!
//! The kernel converts x to f16 when it stages it, so the reference reads x
//! rounded to f16 (exactly what the matrix units multiply); what remains is
//! f32 accumulation in another order, held to `gemm::TOLERANCE`.
//!
//! Needs an adapter with cooperative matrices: run under the Mesa 26 runner
//! (`tools/mesa-next.sh`, then `EWAM_REQUIRE_COOP=1
//! CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER=$PWD/tools/mesa-next-run cargo
//! test --release --test kernel_gemm_coop`). Elsewhere the tests skip with a
//! line, and fail under `EWAM_REQUIRE_COOP=1`.

mod common;

use common::expect_err;

use ewam::kernels::gemm::*;
use ewam::kernels::gpu::coop_tile;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::tensor::quantize;
use ewam::Context;

/// The context and its matrix-unit tile sides, or a skip.
fn coop() -> Option<(&'static Context, Vec<CoopTile>)> {
    let ctx = common::ctx()?;
    let Some(side) = coop_tile(ctx) else {
        common::skip_unless_required(
            "EWAM_REQUIRE_COOP",
            &format!(
                "no f16 -> f32 cooperative matrices with a fixed subgroup size on {} (run under tools/mesa-next-run)",
                ctx.describe()
            ),
        );
        return None;
    };
    let tiles = coop_tiles(ctx);
    assert!(
        tiles.iter().any(|t| t.side() == side),
        "coop_tile says {side}, coop_tiles {tiles:?}"
    );
    Some((ctx, tiles))
}

/// One case.
#[derive(Clone, Copy, Debug)]
struct Case {
    m: usize,
    n: usize,
    k: usize,
    /// The checkpoint's dtype: f16, or bf16 converted to f16 at upload.
    from: Dtype,
    bias: bool,
    act: Activation,
    out: Output,
    gate_weight: bool,
    grouped: bool,
}

impl Case {
    fn plain(m: usize, n: usize, k: usize, from: Dtype) -> Case {
        Case {
            m,
            n,
            k,
            from,
            bias: false,
            act: Activation::None,
            out: Output::Store,
            gate_weight: false,
            grouped: false,
        }
    }
}

/// Run one case on the matrix units and compare; returns the report line.
fn check(ctx: &Context, seed: u64, c: Case, tile: CoopTile) -> String {
    let mut rng = SplitMix64::new(seed);
    let (m, n, k) = (c.m, c.n, c.k);
    let (xmap, ymap) = if c.grouped {
        (
            RowMap::grouped(k + 4, 5, 8, 2),
            RowMap::grouped(n + 3, 5, 7, 1),
        )
    } else {
        (RowMap::dense(k), RowMap::dense(n))
    };
    let x = common::rand(&mut rng, xmap.extent(m, k).max(1));
    // Weights as a checkpoint of dtype `from` holds them, then as f16 (the
    // matrix units' operand type).
    let w = quantize(
        &quantize(&common::rand(&mut rng, n * k), c.from),
        Dtype::F16,
    );
    let b = quantize(&common::rand(&mut rng, n), Dtype::F16);
    let y0 = common::rand(&mut rng, ymap.extent(m, n).max(1));
    let table_ld = n + 2;
    let table = common::rand(&mut rng, 3 * table_ld + 1);
    let slots: Vec<u32> = (0..m).map(|_| rng.below(3) as u32).collect();
    let gw = quantize(&common::rand(&mut rng, n + 3), Dtype::F16);

    let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
    let wt = ctx.upload("w", &[n, k], Dtype::F16, &w).unwrap();
    let bt = ctx.upload("b", &[n], Dtype::F16, &b).unwrap();
    let yt = ctx.upload_f32("y", &[y0.len()], &y0).unwrap();
    let tt = ctx.upload_f32("table", &[table.len()], &table).unwrap();
    let st = ctx.upload_u32("slots", &[m], &slots).unwrap();
    let gwt = ctx.upload("gw", &[gw.len()], Dtype::F16, &gw).unwrap();
    let gated = c.out == Output::Gated;
    let mut a = GemmArgs::new("coop", &xt, &wt, &yt, m);
    a.x_rows = xmap;
    a.y_rows = ymap;
    a.bias = c.bias.then_some(&bt);
    a.act = c.act;
    a.out = c.out;
    a.gate = gated.then_some(Gate {
        weight: c.gate_weight.then_some((&gwt, 3)),
        table: &tt,
        table_offset: 1,
        table_ld,
        slots: &st,
    });
    a.strategy = Strategy::Coop(tile);
    let d = gemm_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?} {tile:?}: {e}"));
    ctx.run("gemm coop test", &d).unwrap();
    let got = ctx.download(&yt).unwrap();

    let mut want = y0.clone();
    let gate_cpu = gated.then_some(GateCpu {
        weight: c.gate_weight.then_some((&gw[..], 3)),
        table: &table,
        table_offset: 1,
        table_ld,
        slots: &slots,
    });
    let x16 = quantize(&x, Dtype::F16);
    let bias = c.bias.then_some(&b[..]);
    gemm_cpu(
        &x16, xmap, &w, bias, &mut want, ymap, m, n, k, c.act, c.out, gate_cpu,
    );
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "coop gemm {c:?} with {tile:?}: {r}");
    format!(
        "m={m} n={n} k={k} from {}: worst abs {:.2e} at {}",
        c.from, r.worst_abs, r.worst_index
    )
}

#[test]
fn coop_gemm_matches_cpu_on_edge_shapes() {
    let Some((ctx, tiles)) = coop() else { return };
    assert!(!tiles.is_empty(), "the adapter's tile was rejected");
    let mut seed = 1;
    for tile in tiles {
        let bt = (COOP_TILES_PER_SIDE * tile.side()) as usize;
        let ms = [1, bt - 1, bt + 1, 133];
        let ns = [1, bt - 1, bt + 1, 301];
        let ks = [tile.side() as usize, 3 * bt + 5, 7, 40 * bt + 1];
        let mut last = String::new();
        for (i, &m) in ms.iter().enumerate() {
            for (j, &n) in ns.iter().enumerate() {
                let from = [Dtype::F16, Dtype::BF16][(i + j) % 2];
                seed += 1;
                last = check(ctx, seed, Case::plain(m, n, ks[(i + j) % 4], from), tile);
            }
        }
        eprintln!("coop {tile:?}: all edge shapes pass (last: {last})");
    }
}

#[test]
fn coop_gemm_epilogues_and_row_maps() {
    let Some((ctx, tiles)) = coop() else { return };
    let epilogues = [
        (true, Activation::None, Output::Store, false),
        (true, Activation::Gelu, Output::Store, false),
        (true, Activation::Silu, Output::Store, false),
        (false, Activation::None, Output::Residual, false),
        (true, Activation::None, Output::Gated, true),
        (true, Activation::None, Output::Gated, false),
        (true, Activation::Gelu, Output::Residual, false),
    ];
    let mut seed = 500;
    for tile in tiles {
        for (i, &(bias, act, out, gate_weight)) in epilogues.iter().enumerate() {
            for grouped in [false, true] {
                let c = Case {
                    m: 21,
                    n: 70,
                    k: 40,
                    from: [Dtype::F16, Dtype::BF16][(i + grouped as usize) % 2],
                    bias,
                    act,
                    out,
                    gate_weight,
                    grouped,
                };
                seed += 1;
                check(ctx, seed, c, tile);
            }
        }
        eprintln!("coop {tile:?}: every epilogue, dense and grouped rows, pass");
    }
}

/// The matrix-unit kernel needs f16 weights and the adapter's configuration;
/// anything else is an error naming the kernel and the cause.
#[test]
fn coop_gemm_rejects_what_it_cannot_run() {
    let Some(ctx) = common::ctx() else { return };
    let x = ctx.zeros("x", &[4, 8], Dtype::F32).unwrap();
    let y = ctx.zeros("y", &[4, 6], Dtype::F32).unwrap();
    let wb = ctx.zeros("w.bf16", &[6, 8], Dtype::BF16).unwrap();
    let wh = ctx.zeros("w.f16", &[6, 8], Dtype::F16).unwrap();
    match coop_tile(ctx) {
        Some(side) => {
            let tile = CoopTile::of_side(side).unwrap();
            let mut a = GemmArgs::new("bf16", &x, &wb, &y, 4);
            a.strategy = Strategy::Coop(tile);
            expect_err(
                gemm_gpu(ctx, &a),
                &["gemm `bf16`", "`w.bf16`", "bf16", "f16"],
            );
            if side == 8 {
                let mut a = GemmArgs::new("big", &x, &wh, &y, 4);
                a.strategy = Strategy::Coop(CoopTile::T16);
                expect_err(gemm_gpu(ctx, &a), &["gemm `big`", "16x16x16"]);
            }
        }
        None => {
            let mut a = GemmArgs::new("none", &x, &wh, &y, 4);
            a.strategy = Strategy::Coop(CoopTile::T8);
            expect_err(gemm_gpu(ctx, &a), &["gemm `none`", "cooperative matrices"]);
        }
    }
}
