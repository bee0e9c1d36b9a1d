//! The fused masked attention kernel against `attention_cpu`: random segment
//! sizes (empty VL, single-token segments, lengths off tile multiples),
//! batches of 1, 2 and 5 with different VL lengths, both condition modes,
//! every intervention source, injection, telemetry, f16 K/V storage, and a
//! proof that hidden tiles are never read (NaN in every hidden key row).

mod common;

use common::attention::*;

use ewam::kernels::attention::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, Error};
use ewam::tensor::quantize;
use ewam::Context;

/// One call with every SIMT kernel against `attention_cpu` (outputs to
/// `TOLERANCE`); the GPU telemetry per segment.
#[allow(clippy::too_many_arguments)]
fn run_case(
    ctx: &Context,
    sc: &Scenario,
    segs: &[QuerySeg],
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    gpu_inputs: &[Vec<f32>],
    label: &str,
) -> Vec<[f64; 5]> {
    let k = Kernels {
        strategies: strategies(ctx),
        round_f16: false,
        tol: TOLERANCE,
        lanes: None,
        out_f16: false,
    };
    compare_call(
        ctx, sc, segs, hide_mask, inject, step, gpu_inputs, label, &k,
    )
    .0
}

/// Every attention kernel this adapter can run, each tested explicitly.
fn strategies(ctx: &Context) -> Vec<AttentionStrategy> {
    let mut v = vec![AttentionStrategy::Tiled];
    if ewam::kernels::gpu::subgroup_available(ctx) {
        v.push(AttentionStrategy::Subgroup);
    } else {
        eprintln!(
            "adapter lacks subgroups of >= 8 lanes: AttentionStrategy::Subgroup not tested here"
        );
    }
    v
}

#[test]
fn per_step_rows_match_reference_across_batches_modes_and_dims() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(11);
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
                let tel = run_case(
                    ctx,
                    &sc,
                    &segs,
                    0,
                    None,
                    0,
                    &sc.inputs,
                    &format!("case {i} per-step"),
                );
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
                // The once-per-call rows: VL over VL, condition over condition
                // (isolated) or condition + future (full).
                let segs =
                    joint_segments(&sc.streams, &["vl", "condition"], &vis, batch, false).unwrap();
                run_case(
                    ctx,
                    &sc,
                    &segs,
                    0,
                    None,
                    0,
                    &sc.inputs,
                    &format!("case {i} once-per-call"),
                );
            }
        }
        eprintln!("sizes {s:?}: per-step and once-per-call rows match in both modes");
    }
}

#[test]
fn every_intervention_source_and_injection() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(21);
    let s = random_sizes(&mut rng, 2, 64);
    let sc = Scenario::new(&mut rng, s.clone(), true);
    let segs = joint_segments(&sc.streams, &["future", "action"], &spec(false), 2, true).unwrap();
    for src in Source::ALL {
        let tel = run_case(
            ctx,
            &sc,
            &segs,
            src.bit(),
            None,
            0,
            &sc.inputs,
            &format!("hide {}", src.name()),
        );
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
    // Hide everything but action: all mass on action.
    let all_but_action = Source::ALL
        .iter()
        .filter(|s| **s != Source::Action)
        .fold(0, |m, s| m | s.bit());
    let tel = run_case(
        ctx,
        &sc,
        &segs,
        all_but_action,
        None,
        0,
        &sc.inputs,
        "only action",
    );
    for (seg, t) in segs.iter().zip(&tel) {
        if seg.telemetry && seg.steered {
            let a = t[Source::Action as usize] / (seg.rows * s.heads) as f64;
            assert!((a - 1.0).abs() < 1e-6, "allocation on action {a}");
        }
    }
    // Injected future K/V at step 1: injected rows mirror the live video rows,
    // so the future stream's row 0 is row `cond` of each sample.
    let mut streams = sc.streams.clone();
    streams[1].inject_row0 = s.cond;
    let segs = joint_segments(&streams, &["future", "action"], &spec(false), 2, true).unwrap();
    run_case(
        ctx,
        &sc,
        &segs,
        0,
        Some(sc.inject()),
        1,
        &sc.inputs,
        "inject future",
    );
}

/// Every key row a query must not see is NaN on the GPU; outputs stay
/// finite and equal the reference computed from the clean data. Covers VL
/// padding, future keys for isolated condition queries, and hidden sources.
#[test]
fn hidden_tiles_are_never_read() {
    let Some(ctx) = common::ctx() else { return };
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
    // VL padding rows: never keys.
    for b in 0..s.batch {
        for r in s.vl[b]..s.vl_max {
            let row = (b * s.vl_max + r) * 3 * hd;
            poisoned[VL][row + hd..row + 3 * hd].fill(f32::NAN);
        }
    }
    let segs = joint_segments(&sc.streams, &["future", "action"], &spec(false), 2, true).unwrap();
    run_case(ctx, &sc, &segs, 0, None, 0, &poisoned, "NaN VL padding");

    // Isolated condition queries never read future keys.
    let mut p2 = poisoned.clone();
    for b in 0..s.batch {
        for r in s.cond..vrows {
            let row = (b * vrows + r) * 3 * hd;
            p2[VIDEO][row + hd..row + 3 * hd].fill(f32::NAN);
        }
    }
    let segs = joint_segments(&sc.streams, &["condition"], &spec(false), 2, false).unwrap();
    run_case(
        ctx,
        &sc,
        &segs,
        0,
        None,
        0,
        &p2,
        "NaN future for isolated condition",
    );

    // Action queries with VL hidden: the whole VL input may be NaN.
    let mut p3 = sc.inputs.clone();
    p3[VL].fill(f32::NAN);
    let segs = joint_segments(&sc.streams, &["action"], &spec(false), 2, true).unwrap();
    let vl_bits = Source::VlText.bit() | Source::VlImage.bit();
    run_case(
        ctx,
        &sc,
        &segs,
        vl_bits,
        None,
        0,
        &p3,
        "NaN VL hidden from action",
    );
}

#[test]
fn f16_kv_storage() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(41);
    let (heads, d) = (3, 64);
    let hd = heads * d;
    for (nq, nk) in [(1, 1), (15, 17), (40, 70)] {
        // Input 0: f32 queries; input 1: f16 K/V `[nk, 2 HD]`.
        let q = common::rand(&mut rng, nq * hd);
        let kv = quantize(&common::rand(&mut rng, nk * 2 * hd), Dtype::F16);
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
        let tl = TileList::build(
            std::slice::from_ref(&seg),
            hd,
            &[q.len(), kv.len(), 0, 0, 0],
        )
        .unwrap();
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
        attention_cpu(
            [&q, &kv, &[], &[], &[]],
            std::slice::from_ref(&seg),
            heads,
            d,
            0,
            None,
            0,
            &mut want,
        );
        for strategy in strategies(ctx) {
            let args = AttentionArgs {
                label: "f16",
                heads,
                head_dim: d,
                inputs: [Some(&qt), Some(&kvt), None, None, None],
                out: &out,
                qtiles: &qtl,
                ktiles: &ktl,
                n_qtiles: tl.n_qtiles,
                telemetry: None,
                step: None,
                hide_mask: 0,
                inject: None,
                kv_f16: true,
                split_steered: false,
                strategy,
            };
            ctx.run("f16", &attention_gpu(ctx, &args).unwrap()).unwrap();
            let got = ctx.download(&out).unwrap();
            let r = TOLERANCE.compare(&got, &want);
            assert!(r.ok, "f16 K/V nq={nq} nk={nk} {strategy:?}: {r}");
        }
    }
}

fn err_text<T: std::fmt::Debug>(r: Result<T, Error>) -> String {
    r.expect_err("expected an error").to_string()
}

#[test]
fn bad_segments_are_named() {
    let mut rng = SplitMix64::new(51);
    let s = random_sizes(&mut rng, 2, 32);
    let sc = Scenario::new(&mut rng, s.clone(), false);
    let hd = s.heads * s.head_dim;
    let input_len: [usize; 5] = std::array::from_fn(|i| sc.inputs[i].len());
    // Mismatched width (head count or dim) of one segment.
    let mut streams = sc.streams.clone();
    streams[2].width = hd + 32;
    let segs = joint_segments(&streams, &["action"], &spec(false), 2, true).unwrap();
    let e = err_text(TileList::build(&segs, hd, &input_len));
    assert!(e.contains("`action[0]`") && e.contains("width"), "{e}");
    // A VL length longer than its buffer.
    let mut streams = sc.streams.clone();
    streams[3].rows[1] = s.vl_max + 1;
    let e = err_text(joint_segments(&streams, &["action"], &spec(false), 2, true));
    assert!(
        e.contains("`vl`") && e.contains("longer than its buffer"),
        "{e}"
    );
    // A visibility table naming an unknown segment.
    let vis = spec(false).with("action", &["future", "audio"]);
    let e = err_text(joint_segments(&sc.streams, &["action"], &vis, 2, true));
    assert!(e.contains("unknown segment `audio`"), "{e}");
    // A segment that runs past its input.
    let mut streams = sc.streams.clone();
    streams[0].k_base += sc.inputs[0].len();
    let segs = joint_segments(&streams, &["future"], &spec(false), 2, false).unwrap();
    let e = err_text(TileList::build(&segs, hd, &input_len));
    assert!(
        e.contains("condition") && e.contains("input 0 holds"),
        "{e}"
    );
}

/// The naive materialised path (the benchmark's baseline) computes the same
/// attention as the reference.
#[test]
fn naive_path_matches_reference() {
    use ewam::kernels::attention_naive::*;
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(61);
    let s = random_sizes(&mut rng, 2, 32);
    let sc = Scenario::new(&mut rng, s.clone(), true);
    let hd = s.heads * s.head_dim;
    let segs = joint_segments(&sc.streams, &["future", "action"], &spec(false), 2, false).unwrap();
    let host: [&[f32]; 5] = std::array::from_fn(|i| &sc.inputs[i][..]);
    let d = dense_from_segments(host, &segs, hd);
    let qt = ctx.upload_f32("q", &[d.q.len()], &d.q).unwrap();
    let kvt = ctx.upload_f32("kv", &[d.kv.len()], &d.kv).unwrap();
    let mt = ctx.upload_u32("mask", &[d.mask.len()], &d.mask).unwrap();
    let st = ctx
        .zeros("scores", &[s.heads * d.nq * d.nk], Dtype::F32)
        .unwrap();
    let ot = ctx.zeros("out", &[d.nq * hd], Dtype::F32).unwrap();
    let args = NaiveArgs {
        q: &qt,
        q_ld: hd,
        kv: &kvt,
        k_ld: hd,
        v_off: d.nk * hd,
        mask: &mt,
        scores: &st,
        out: &ot,
        nq: d.nq,
        nk: d.nk,
        heads: s.heads,
        head_dim: s.head_dim,
    };
    ctx.run("naive", &attention_naive_gpu(ctx, &args).unwrap())
        .unwrap();
    let got = ctx.download(&ot).unwrap();
    let mut want_seg = vec![0.0; sc.out_len];
    attention_cpu(host, &segs, s.heads, s.head_dim, 0, None, 0, &mut want_seg);
    let want: Vec<f32> = d
        .o_rows
        .iter()
        .flat_map(|&o| want_seg[o..o + hd].to_vec())
        .collect();
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "naive path: {r}");
}
