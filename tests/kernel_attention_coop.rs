//! The matrix-unit attention kernel (`AttentionStrategy::Coop`, cooperative
//! matrices) against `attention_cpu`, on every tile side the adapter has:
//! the cases of tests/kernel_attention.rs (random segment sizes with empty VL
//! and single-token segments, batches of 1, 2 and 5 with different VL
//! lengths, both condition modes, every intervention source, injection,
//! telemetry summing to 1, f16 K/V storage, NaN in every hidden key row) and
//! the errors of launches it cannot run.
//!
//! The kernel rounds Q, K and V to f16 when it stages them, so the reference
//! reads them rounded (exactly what the matrix units multiply); what remains
//! is P rounded to f16 for P V, held to `attention::COOP_TOLERANCE` (derived
//! there and in docs/DECISIONS.md), and f32 accumulation in another order.
//! Telemetry uses the f32 probabilities and keeps the 1e-5 bound of the SIMT
//! kernels.
//!
//! Needs an adapter with cooperative matrices: run under the Mesa 26 runner
//! (`tools/mesa-next.sh`, then `EWAM_REQUIRE_COOP=1
//! CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER=$PWD/tools/mesa-next-run cargo
//! test --release --test kernel_attention_coop`). Elsewhere the tests skip
//! with a line, and fail under `EWAM_REQUIRE_COOP=1`.

mod common;

use common::attention::*;

use common::expect_err;

use ewam::kernels::attention::*;
use ewam::kernels::gemm::{coop_tiles, CoopTile};
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, Gpu};
use ewam::tensor::quantize;
use ewam::Context;

/// The context and the matrix-unit strategies it runs, or a skip: per
/// tile side, 32 and 64 keys per block, 4, 2 and 1 slots, split-KV in 2
/// and 3 shares (on the action query tiles).
fn coop() -> Option<(&'static Context, Vec<AttentionStrategy>)> {
    let ctx = common::gpu::coop_ctx()?;
    let mut v = Vec::new();
    for tile in coop_tiles(ctx) {
        for (kb, slots, kv_split) in [(32, 4, 1), (64, 2, 2), (32, 1, 3), (64, 4, 1)] {
            v.push(AttentionStrategy::Coop(AttnCoop {
                tile,
                kb,
                slots,
                kv_split,
            }));
        }
    }
    assert!(!v.is_empty(), "coop_tile is set but coop_tiles is empty");
    Some((ctx, v))
}

/// The strategies that run at head_dim `d` (the slots must divide the O
/// tiles, the block fit workgroup memory).
fn fitting(ctx: &Context, strategies: &[AttentionStrategy], d: usize) -> Vec<AttentionStrategy> {
    strategies
        .iter()
        .copied()
        .filter(|s| match s {
            AttentionStrategy::Coop(c) => c.check(ctx, "test", d).is_ok(),
            _ => true,
        })
        .collect()
}

/// `v` as the matrix units see it.
fn f16(v: &[f32]) -> Vec<f32> {
    quantize(v, Dtype::F16)
}

/// One call with each matrix-unit kernel against `attention_cpu` on
/// f16-rounded inputs (outputs to `COOP_TOLERANCE`); the GPU telemetry per
/// segment and the worst absolute error.
#[allow(clippy::too_many_arguments)]
fn run_case(
    ctx: &Context,
    strategies: &[AttentionStrategy],
    sc: &Scenario,
    segs: &[QuerySeg],
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    gpu_inputs: &[Vec<f32>],
    label: &str,
) -> (Vec<[f64; 5]>, f32) {
    let k = Kernels {
        strategies: fitting(ctx, strategies, sc.s.head_dim),
        round_f16: true,
        tol: COOP_TOLERANCE,
        lanes: None,
        out_f16: false,
    };
    assert!(
        !k.strategies.is_empty(),
        "{label}: no strategy fits d = {}",
        sc.s.head_dim
    );
    compare_call(
        ctx, sc, segs, hide_mask, inject, step, gpu_inputs, label, &k,
    )
}

#[test]
fn per_step_rows_match_reference_across_batches_modes_and_dims() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let mut rng = SplitMix64::new(11);
    let mut worst = 0.0f32;
    let mut cases = 0;
    for (i, (batch, d)) in [(1, 32), (2, 64), (5, 32), (2, 128), (1, 64)]
        .into_iter()
        .enumerate()
    {
        let s = random_sizes(&mut rng, batch, d);
        for full in [false, true] {
            for cached in [false, true] {
                let sc = Scenario::new(&mut rng, s.clone(), cached);
                let vis = spec(full);
                let segs =
                    joint_segments(&sc.streams, &["future", "action"], &vis, batch, true).unwrap();
                let label = format!("case {i} per-step");
                let (tel, w) =
                    run_case(ctx, &strategies, &sc, &segs, 0, None, 0, &sc.inputs, &label);
                worst = worst.max(w);
                // Every query stream's allocation sums to 1 per sample once normalised.
                for (seg, t) in segs.iter().zip(&tel) {
                    if seg.telemetry {
                        let total: f64 = t.iter().sum::<f64>() / (seg.rows * s.heads) as f64;
                        assert!(
                            (total - 1.0).abs() < 1e-5,
                            "{}: allocation sums to {total}",
                            seg.name
                        );
                    }
                }
                let segs =
                    joint_segments(&sc.streams, &["vl", "condition"], &vis, batch, false).unwrap();
                let label = format!("case {i} once-per-call");
                let (_, w) = run_case(ctx, &strategies, &sc, &segs, 0, None, 0, &sc.inputs, &label);
                worst = worst.max(w);
                cases += 2;
            }
        }
        eprintln!("sizes {s:?}: per-step and once-per-call rows match in both modes");
    }
    eprintln!(
        "{cases} calls x {strategies:?}: worst abs error {worst:.3e} (tolerance {:?})",
        COOP_TOLERANCE
    );
}

#[test]
fn every_intervention_source_and_injection() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let mut rng = SplitMix64::new(21);
    let s = random_sizes(&mut rng, 2, 64);
    let sc = Scenario::new(&mut rng, s.clone(), true);
    let segs = joint_segments(&sc.streams, &["future", "action"], &spec(false), 2, true).unwrap();
    let mut worst = 0.0f32;
    for src in Source::ALL {
        let label = format!("hide {}", src.name());
        let (tel, w) = run_case(
            ctx,
            &strategies,
            &sc,
            &segs,
            src.bit(),
            None,
            0,
            &sc.inputs,
            &label,
        );
        worst = worst.max(w);
        for (seg, t) in segs.iter().zip(&tel) {
            // Interventions act on the steered (action) queries only.
            if seg.telemetry && seg.steered {
                assert_eq!(
                    t[src as usize],
                    0.0,
                    "hidden source {} has mass",
                    src.name()
                );
            }
        }
    }
    let all_but_action = Source::ALL
        .iter()
        .filter(|s| **s != Source::Action)
        .fold(0, |m, s| m | s.bit());
    let (tel, w) = run_case(
        ctx,
        &strategies,
        &sc,
        &segs,
        all_but_action,
        None,
        0,
        &sc.inputs,
        "only action",
    );
    worst = worst.max(w);
    for (seg, t) in segs.iter().zip(&tel) {
        if seg.telemetry && seg.steered {
            let a = t[Source::Action as usize] / (seg.rows * s.heads) as f64;
            assert!((a - 1.0).abs() < 1e-6, "allocation on action {a}");
        }
    }
    // Injected future K/V at step 1 (rows mirror the live video rows).
    let mut streams = sc.streams.clone();
    streams[1].inject_row0 = s.cond;
    let segs = joint_segments(&streams, &["future", "action"], &spec(false), 2, true).unwrap();
    let (_, w) = run_case(
        ctx,
        &strategies,
        &sc,
        &segs,
        0,
        Some(sc.inject()),
        1,
        &sc.inputs,
        "inject future",
    );
    worst = worst.max(w);
    eprintln!("every hidden source and injection: worst abs error {worst:.3e}");
}

/// Every key row a query must not see is NaN on the GPU; outputs stay
/// finite and equal the reference computed from the clean data.
#[test]
fn hidden_tiles_are_never_read() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let mut rng = SplitMix64::new(31);
    let s = Sizes {
        batch: 2,
        heads: 2,
        head_dim: 32,
        cond: 19,
        future: 33,
        action: 21,
        vl_max: 37,
        vl: vec![5, 36],
    };
    let sc = Scenario::new(&mut rng, s.clone(), false);
    let hd = s.heads * s.head_dim;
    let vrows = s.cond + s.future;
    let mut poisoned = sc.inputs.clone();
    for b in 0..s.batch {
        for r in s.vl[b]..s.vl_max {
            let row = (b * s.vl_max + r) * 3 * hd;
            poisoned[VL][row + hd..row + 3 * hd].fill(f32::NAN);
        }
    }
    let vis = spec(false);
    let segs = joint_segments(&sc.streams, &["future", "action"], &vis, 2, true).unwrap();
    let run = |segs: &[QuerySeg], hide: u32, slots: &[Vec<f32>], label: &str| {
        run_case(ctx, &strategies, &sc, segs, hide, None, 0, slots, label)
    };
    run(&segs, 0, &poisoned, "NaN VL padding");
    let mut p2 = poisoned.clone();
    for b in 0..s.batch {
        for r in s.cond..vrows {
            let row = (b * vrows + r) * 3 * hd;
            p2[VIDEO][row + hd..row + 3 * hd].fill(f32::NAN);
        }
    }
    let segs = joint_segments(&sc.streams, &["condition"], &vis, 2, false).unwrap();
    run(&segs, 0, &p2, "NaN future for isolated condition");
    let mut p3 = sc.inputs.clone();
    p3[VL].fill(f32::NAN);
    let segs = joint_segments(&sc.streams, &["action"], &vis, 2, true).unwrap();
    let vl_bits = Source::VlText.bit() | Source::VlImage.bit();
    run(&segs, vl_bits, &p3, "NaN VL hidden from action");
}

#[test]
fn f16_kv_storage() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let mut rng = SplitMix64::new(41);
    let (heads, d) = (3, 64);
    let hd = heads * d;
    for (nq, nk) in [(1, 1), (15, 17), (40, 70)] {
        let q = common::rand(&mut rng, nq * hd);
        let kv = f16(&common::rand(&mut rng, nk * 2 * hd));
        let seg = QuerySeg {
            name: "q".into(),
            input: 0,
            q_base: 0,
            q_ld: hd,
            rows: nq,
            width: hd,
            o_base: 0,
            o_ld: hd,
            keys: vec![KeySeg {
                name: "kv".into(),
                input: 1,
                k_base: 0,
                v_base: hd,
                ld: 2 * hd,
                rows: nk,
                width: hd,
                source: Some(Source::Future.id()),
                inject_row0: 0,
            }],
            telemetry: false,
            steered: false,
        };
        let segs = std::slice::from_ref(&seg);
        let tl = TileList::build(segs, hd, &[q.len(), kv.len(), 0, 0, 0]).unwrap();
        let qt = ctx.upload_f32("q", &[q.len()], &q).unwrap();
        let kvt = ctx.upload("kv", &[kv.len()], Dtype::F16, &kv).unwrap();
        let out = ctx.zeros("out", &[nq * hd], Dtype::F32).unwrap();
        let qtl = ctx
            .upload_u32("qt", &[tl.qtiles.len()], &tl.qtiles)
            .unwrap();
        let ktl = ctx
            .upload_u32("kt", &[tl.ktiles.len()], &tl.ktiles)
            .unwrap();
        let mut want = vec![0.0; nq * hd];
        let q16 = f16(&q);
        attention_cpu(
            [&q16, &kv, &[], &[], &[]],
            segs,
            heads,
            d,
            0,
            None,
            0,
            &mut want,
        );
        for strategy in fitting(ctx, &strategies, d) {
            let inputs = [Some(&qt), Some(&kvt), None, None, None];
            let mut args = AttentionArgs::new("f16", heads, d, inputs, &out, &qtl, &ktl, 1);
            args.n_qtiles = tl.n_qtiles;
            args.kv_f16 = true;
            args.strategy = strategy;
            ctx.run("f16", &attention_gpu(ctx, &args).unwrap()).unwrap();
            let got = ctx.download(&out).unwrap();
            let r = COOP_TOLERANCE.compare(&got, &want);
            assert!(r.ok, "f16 K/V nq={nq} nk={nk} {strategy:?}: {r}");
        }
    }
}

/// Launches the matrix-unit kernel cannot run are errors naming the kernel
/// and the cause: a tile side the adapter lacks (every side without
/// cooperative matrices), a head_dim that is not a multiple of the side.
#[test]
fn coop_attention_rejects_what_it_cannot_run() {
    let Some(ctx) = common::ctx() else { return };
    let tiles = coop_tiles(ctx);
    let zeros = |n: usize| ctx.zeros("z", &[n], Dtype::F32).unwrap();
    let (x, out) = (zeros(4096), zeros(4096));
    let qt = ctx.zeros("qt", &[QT], Dtype::U32).unwrap();
    let kt = ctx.zeros("kt", &[KT], Dtype::U32).unwrap();
    let inputs = [Some(&x), None, None, None, None];
    for (tile, d) in [(CoopTile::T8, 64), (CoopTile::T16, 64), (CoopTile::T16, 40)] {
        let mut a = AttentionArgs::new("bad", 1, d, inputs, &out, &qt, &kt, 1);
        a.strategy = AttentionStrategy::Coop(AttnCoop::new(tile));
        let r = attention_gpu(ctx, &a);
        if !tiles.contains(&tile) {
            expect_err(r, &["attention `bad`", "cooperative matrices"]);
        } else if d % tile.side() as usize != 0 {
            expect_err(r, &["attention `bad`", "head_dim", "40"]);
        } else {
            assert!(r.is_ok(), "{tile:?} d={d}: {:?}", r.err());
        }
    }
}

/// Launches the kernel cannot run with its override set are errors naming
/// the set: slots that do not divide the O tiles, a block size other than
/// 32 or 64.
#[test]
fn coop_attention_rejects_bad_override_sets() {
    let Some((ctx, _)) = coop() else { return };
    let zeros = |n: usize| ctx.zeros("z", &[n], Dtype::F32).unwrap();
    let (x, out) = (zeros(4096), zeros(4096));
    let qt = ctx.zeros("qt", &[QT], Dtype::U32).unwrap();
    let kt = ctx.zeros("kt", &[KT], Dtype::U32).unwrap();
    let inputs = [Some(&x), None, None, None, None];
    let tile = coop_tiles(ctx)[0];
    for (kb, slots, d) in [(48, 4, 64), (32, 3, 64), (32, 1, 128)] {
        let mut a = AttentionArgs::new("bad", 1, d, inputs, &out, &qt, &kt, 1);
        let c = AttnCoop {
            tile,
            kb,
            slots,
            kv_split: 1,
        };
        a.strategy = AttentionStrategy::Coop(c);
        let r = attention_gpu(ctx, &a);
        if tile.side() == 16 && d == 128 && slots == 1 {
            continue; // 8 O tiles in one slot: fits at 16x16
        }
        expect_err(r, &["attention `bad`", &c.name()]);
    }
}

/// Workgroups sized for other subgroup sizes than the driver's: twice the
/// planned subgroups (the spare ones repeat the last slot), half of them
/// (the slots in two passes), on the per-step rows with telemetry and
/// split-KV.
#[test]
fn coop_attention_any_subgroup_size_in_force() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let actual = ctx.adapter_info().subgroup_max_size;
    let (sc, segs) = per_step_scenario(&mut SplitMix64::new(51), 2, 64);
    for lanes in [actual * 2, actual / 2] {
        let k = Kernels {
            strategies: fitting(ctx, &strategies, 64),
            round_f16: true,
            tol: COOP_TOLERANCE,
            lanes: Some(lanes),
            out_f16: false,
        };
        let label = format!("sized for {lanes} lanes on {actual}");
        let (_, w) = compare_call(ctx, &sc, &segs, 0, None, 0, &sc.inputs, &label, &k);
        eprintln!("{label}: worst abs error {w:.3e}");
    }
}

/// The output stored as f16 (what the O projection reads at the f16
/// precision), on the per-step and once-per-call rows, with split-KV.
#[test]
fn coop_attention_f16_output() {
    let Some((ctx, strategies)) = coop() else {
        return;
    };
    let mut rng = SplitMix64::new(61);
    for d in [32, 64] {
        let s = random_sizes(&mut rng, 2, d);
        let sc = Scenario::new(&mut rng, s.clone(), true);
        let vis = spec(false);
        for streams in [&["future", "action"][..], &["vl", "condition"][..]] {
            let segs =
                joint_segments(&sc.streams, streams, &vis, 2, streams[0] == "future").unwrap();
            let k = Kernels {
                strategies: fitting(ctx, &strategies, d),
                round_f16: true,
                tol: COOP_TOLERANCE,
                lanes: None,
                out_f16: true,
            };
            let label = format!("f16 out d={d} {streams:?}");
            let (_, w) = compare_call(ctx, &sc, &segs, 0, None, 0, &sc.inputs, &label, &k);
            eprintln!("{label}: worst abs error {w:.3e}");
        }
    }
}
