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

use common::gemm::{check, Case};

use common::expect_err;

use ewam::kernels::gemm::*;
use ewam::kernels::gpu::coop_tile;
use ewam::kernels::Dtype;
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
                let c = Case::plain(m, n, ks[(i + j) % 4], from);
                last = check(ctx, seed, c, Strategy::Coop(tile), None);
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
        (true, Activation::GeluErf, Output::Store, false),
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
                    dt: [Dtype::F16, Dtype::BF16][(i + grouped as usize) % 2],
                    bias,
                    act,
                    out,
                    gate_weight,
                    grouped,
                };
                seed += 1;
                check(ctx, seed, c, Strategy::Coop(tile), None);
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
