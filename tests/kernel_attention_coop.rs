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

use common::expect_err;

use ewam::kernels::attention::*;
use ewam::kernels::gemm::{coop_tiles, CoopTile};
use ewam::kernels::gpu::coop_tile;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, Tensor};
use ewam::tensor::quantize;
use ewam::Context;

/// The context and the matrix-unit strategies it runs, or a skip.
fn coop() -> Option<(&'static Context, Vec<AttentionStrategy>)> {
    let ctx = common::ctx()?;
    if coop_tile(ctx).is_none() {
        common::skip_unless_required(
            "EWAM_REQUIRE_COOP",
            &format!(
                "no f16 -> f32 cooperative matrices with a fixed subgroup size on {} (run under tools/mesa-next-run)",
                ctx.describe()
            ),
        );
        return None;
    }
    let v: Vec<_> = coop_tiles(ctx)
        .into_iter()
        .map(AttentionStrategy::Coop)
        .collect();
    assert!(!v.is_empty(), "coop_tile is set but coop_tiles is empty");
    Some((ctx, v))
}

/// `v` as the matrix units see it.
fn f16(v: &[f32]) -> Vec<f32> {
    quantize(v, Dtype::F16)
}

/// Sizes of one random scenario.
#[derive(Debug, Clone)]
struct Sizes {
    batch: usize,
    heads: usize,
    head_dim: usize,
    cond: usize,
    future: usize,
    action: usize,
    vl_max: usize,
    vl: Vec<usize>,
}

/// Host copies of the inputs plus the stream layout.
struct Scenario {
    s: Sizes,
    inputs: Vec<Vec<f32>>,
    streams: Vec<Stream>,
    out_len: usize,
}

const VIDEO: usize = 0;
const ACTION: usize = 1;
const COND_CACHE: usize = 2;
const VL: usize = 3;

impl Scenario {
    /// Input 0: video q/k/v `[B, cond + future, 3 HD]`; input 1: action q/k/v;
    /// input 2: a condition K/V cache `[B, cond, 2 HD]` (used when
    /// `cond_cached`); input 3: VL q/k/v `[B, vl_max, 3 HD]`; input 4: injected
    /// K/V mirroring the video rows, `[steps = 2, B * (cond + future), 2 HD]`.
    /// Outputs share one buffer.
    fn new(rng: &mut SplitMix64, s: Sizes, cond_cached: bool) -> Scenario {
        let hd = s.heads * s.head_dim;
        let b = s.batch;
        let vrows = s.cond + s.future;
        let inputs = vec![
            common::rand(rng, b * vrows * 3 * hd),
            common::rand(rng, b * s.action * 3 * hd),
            common::rand(rng, b * s.cond * 2 * hd),
            common::rand(rng, b * s.vl_max * 3 * hd),
            common::rand(rng, 2 * b * vrows * 2 * hd),
        ];
        let mask: Vec<Vec<bool>> = (0..b)
            .map(|_| {
                // Text prefix, an image block, a text suffix (like Qwen3-VL).
                let a = rng.below(s.vl_max + 1);
                let c = a + rng.below(s.vl_max + 1 - a);
                (0..s.vl_max).map(|i| i >= a && i < c).collect()
            })
            .collect();
        let out_rows = b * (vrows + s.action + s.vl_max);
        let stream = |name: &str,
                      input: usize,
                      row0: usize,
                      sample_rows: usize,
                      rows: Vec<usize>,
                      src,
                      o_row0| Stream {
            name: name.into(),
            input,
            q_base: row0 * 3 * hd,
            k_base: row0 * 3 * hd + hd,
            v_base: row0 * 3 * hd + 2 * hd,
            ld: 3 * hd,
            sample_rows,
            rows,
            width: hd,
            source: Some(src),
            image_mask: None,
            o_base: o_row0 * hd,
            o_ld: hd,
            inject_row0: 0,
            q_place: None,
        };
        let mut cond = stream(
            "condition",
            VIDEO,
            0,
            vrows,
            vec![s.cond; b],
            Source::Condition,
            0,
        );
        if cond_cached {
            // Keys from the cache; queries (if any) still from input 0.
            cond.input = COND_CACHE;
            cond.k_base = 0;
            cond.v_base = hd;
            cond.ld = 2 * hd;
            cond.sample_rows = s.cond;
        }
        let mut future = stream(
            "future",
            VIDEO,
            s.cond,
            vrows,
            vec![s.future; b],
            Source::Future,
            s.cond,
        );
        future.o_base = s.cond * hd;
        let action = stream(
            "action",
            ACTION,
            0,
            s.action,
            vec![s.action; b],
            Source::Action,
            b * vrows,
        );
        let mut vl = stream(
            "vl",
            VL,
            0,
            s.vl_max,
            s.vl.clone(),
            Source::VlText,
            b * (vrows + s.action),
        );
        vl.image_mask = Some(mask);
        Scenario {
            s,
            inputs,
            streams: vec![cond, future, action, vl],
            out_len: out_rows * hd,
        }
    }

    fn inject(&self) -> Inject {
        Inject {
            sources: Source::Future.bit(),
            base: 0,
            step_stride: self.s.batch
                * (self.s.cond + self.s.future)
                * 2
                * self.s.heads
                * self.s.head_dim,
            ld: 2 * self.s.heads * self.s.head_dim,
        }
    }
}

/// Run one attention call on the matrix units and the CPU (on f16-rounded
/// inputs) and compare outputs and telemetry; returns the GPU telemetry per
/// segment and the worst absolute output error.
#[allow(clippy::too_many_arguments)]
fn run_case(
    ctx: &Context,
    strategies: &[AttentionStrategy],
    sc: &Scenario,
    segs: &[QuerySeg],
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    gpu_slots: &[Vec<f32>],
    label: &str,
) -> (Vec<[f64; 5]>, f32) {
    let (heads, d) = (sc.s.heads, sc.s.head_dim);
    let hd = heads * d;
    let input_len: [usize; 5] = std::array::from_fn(|i| sc.inputs[i].len());
    let tl = TileList::build(segs, hd, &input_len).unwrap_or_else(|e| panic!("{label}: {e}"));
    let tensors: Vec<Tensor> = gpu_slots
        .iter()
        .enumerate()
        .map(|(i, v)| ctx.upload_f32(&format!("input{i}"), &[v.len()], v).unwrap())
        .collect();
    let sentinel = vec![-7.0f32; sc.out_len];
    let mut want = sentinel.clone();
    let rounded: Vec<Vec<f32>> = sc.inputs.iter().map(|v| f16(v)).collect();
    let host: [&[f32]; 5] = std::array::from_fn(|i| &rounded[i][..]);
    let tel_want = attention_cpu(host, segs, heads, d, hide_mask, inject, step, &mut want);
    let qt = ctx
        .upload_u32("qtiles", &[tl.qtiles.len().max(1)], &pad(&tl.qtiles))
        .unwrap();
    let kt = ctx
        .upload_u32("ktiles", &[tl.ktiles.len().max(1)], &pad(&tl.ktiles))
        .unwrap();
    let tel_len = tl.tel_len(heads).max(1);
    let stepb = ctx.upload_u32("step", &[1], &[step as u32]).unwrap();
    let mut tel_got = Vec::new();
    let mut worst = 0.0f32;
    for &strategy in strategies {
        let out = ctx.upload_f32("out", &[sc.out_len], &sentinel).unwrap();
        let tel = ctx.zeros("tel", &[2 * tel_len], Dtype::F32).unwrap();
        let mut args = AttentionArgs::new(
            label,
            heads,
            d,
            std::array::from_fn(|i| Some(&tensors[i])),
            &out,
            &qt,
            &kt,
            tl.n_qtiles,
        );
        args.telemetry = Some(TelemetryOut {
            buffer: &tel,
            base: 0,
            step_stride: tel_len,
        });
        args.step = Some(&stepb);
        args.hide_mask = hide_mask;
        args.inject = inject;
        args.strategy = strategy;
        let dispatch =
            attention_gpu(ctx, &args).unwrap_or_else(|e| panic!("{label} {strategy:?}: {e}"));
        ctx.run(label, &[dispatch]).unwrap();
        let got = ctx.download(&out).unwrap();
        let tel_all = ctx.download(&tel).unwrap();
        tel_got = tl.reduce_telemetry(&tel_all[step * tel_len..], heads);
        let r = COOP_TOLERANCE.compare(&got, &want);
        assert!(r.ok, "{label} {strategy:?} {:?}: {r}", sc.s);
        worst = worst.max(r.worst_abs);
        for (i, (g, w)) in tel_got.iter().zip(&tel_want).enumerate() {
            for s in 0..5 {
                let denom = (segs[i].rows * heads).max(1) as f64;
                assert!(
                    (g[s] - w[s]).abs() / denom < 1e-5,
                    "{label} {strategy:?}: telemetry of {} source {s}: gpu {} cpu {}",
                    segs[i].name,
                    g[s],
                    w[s]
                );
            }
        }
    }
    (tel_got, worst)
}

fn pad(v: &[u32]) -> Vec<u32> {
    if v.is_empty() {
        vec![0]
    } else {
        v.to_vec()
    }
}

fn random_sizes(rng: &mut SplitMix64, batch: usize, head_dim: usize) -> Sizes {
    let vl_max = 1 + rng.below(40);
    // Sample 0 gets an empty VL segment in odd batches, sample 1 a single token.
    let vl = (0..batch)
        .map(|b| match b {
            0 if batch % 2 == 1 => 0,
            1 => 1,
            _ => 1 + rng.below(vl_max),
        })
        .collect();
    Sizes {
        batch,
        heads: 1 + rng.below(3),
        head_dim,
        cond: 1 + rng.below(20),
        future: 1 + rng.below(40),
        action: [1, 15, 17, 21][rng.below(4)],
        vl_max,
        vl,
    }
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
                let vis = Visibility::spec(full);
                let segs =
                    joint_segments(&sc.streams, &["future", "action"], &vis, batch, true).unwrap();
                let label = format!("case {i} per-step");
                let (tel, w) =
                    run_case(ctx, &strategies, &sc, &segs, 0, None, 0, &sc.inputs, &label);
                worst = worst.max(w);
                // Action allocation sums to 1 per sample once normalised.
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
    let segs = joint_segments(
        &sc.streams,
        &["future", "action"],
        &Visibility::spec(false),
        2,
        true,
    )
    .unwrap();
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
            if seg.telemetry {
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
        if seg.telemetry {
            let a = t[Source::Action as usize] / (seg.rows * s.heads) as f64;
            assert!((a - 1.0).abs() < 1e-6, "allocation on action {a}");
        }
    }
    // Injected future K/V at step 1 (rows mirror the live video rows).
    let mut streams = sc.streams.clone();
    streams[1].inject_row0 = s.cond;
    let segs = joint_segments(
        &streams,
        &["future", "action"],
        &Visibility::spec(false),
        2,
        true,
    )
    .unwrap();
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
    let vis = Visibility::spec(false);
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
                source: Some(Source::Future),
                inject_row0: 0,
            }],
            telemetry: false,
            action: false,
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
        for &strategy in &strategies {
            let inputs = [Some(&qt), Some(&kvt), None, None, None];
            let mut args = AttentionArgs::new("f16", heads, d, inputs, &out, &qtl, &ktl, 1);
            args.n_qtiles = tl.n_qtiles;
            args.kv_f16 = true;
            args.strategy = strategy;
            ctx.run("f16", &[attention_gpu(ctx, &args).unwrap()])
                .unwrap();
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
        a.strategy = AttentionStrategy::Coop(tile);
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
