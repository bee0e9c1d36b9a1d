//! Attention at the paper's token counts: condition 120, future 240, action
//! 21, VL 192 (72 text + 120 image), 24 heads x 128, batch 1, isolated mode.
//!
//! Times, per call: the per-step rows (future + action queries over cached
//! condition/VL keys and fresh future/action keys) and the once-per-call rows
//! (VL over VL, condition over condition), for the fused kernel, the naive
//! materialised GPU path (dense scores for the same query rows against all
//! keys, masked), and the CPU reference. Prints the FLOPs the fused kernel
//! actually does against a dense unmasked attention over all 573 tokens.
//!
//! `cargo bench --bench attention`

use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput};
use ewam::kernels::attention::*;
use ewam::kernels::attention_naive::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dispatch, Dtype, Tensor};
use ewam::models::ewam::visibility::{table, vl_row_sources, Mask, Source};
use ewam::Context;

const HEADS: usize = 24;
const D: usize = 128;
const HD: usize = HEADS * D;
const COND: usize = 120;
const FUTURE: usize = 240;
const ACTION: usize = 21;
const TEXT: usize = 72;
const IMAGE: usize = 120;
const VL: usize = TEXT + IMAGE;
const ALL: usize = COND + FUTURE + ACTION + VL;

struct Setup {
    inputs: Vec<Vec<f32>>,
    streams: Vec<Stream>,
}

/// Inputs as the executor lays them out: 0 future q/k/v, 1 action q/k/v,
/// 2 condition q/k/v (K/V cache), 3 VL q/k/v (K/V cache).
fn setup() -> Setup {
    let mut rng = SplitMix64::new(9);
    let mut rand = |n| rng.uniform_f32(n, -1.0, 1.0);
    let inputs = vec![
        rand(FUTURE * 3 * HD),
        rand(ACTION * 3 * HD),
        rand(COND * 3 * HD),
        rand(VL * 3 * HD),
        vec![0.0; 4],
    ];
    let stream = |name: &str, input, rows, source| Stream {
        name: String::from(name),
        input,
        q_base: 0,
        k_base: HD,
        v_base: 2 * HD,
        ld: 3 * HD,
        sample_rows: rows,
        rows: vec![rows],
        width: HD,
        source: Some(Source::id(source)),
        row_sources: None,
        o_base: 0,
        o_ld: HD,
        inject_row0: 0,
        q_place: None,
    };
    let mut vl = stream("vl", 3, VL, Source::VlText);
    vl.o_base = (FUTURE + ACTION) * HD;
    // Qwen3-VL order: a text prefix, the image block, the rest of the text.
    vl.row_sources = Some(vl_row_sources(&[(0..VL)
        .map(|i| (24..24 + IMAGE).contains(&i))
        .collect()]));
    let mut action = stream("action", 1, ACTION, Source::Action);
    action.o_base = FUTURE * HD;
    let mut cond_s = stream("condition", 2, COND, Source::Condition);
    cond_s.o_base = 0;
    Setup {
        inputs,
        streams: vec![
            cond_s,
            stream("future", 0, FUTURE, Source::Future),
            action,
            vl,
        ],
    }
}

struct Prepared {
    fused: Vec<Dispatch>,
    naive: Vec<Dispatch>,
    segs: Vec<QuerySeg>,
    tiles: TileList,
    _keep: Vec<Tensor>,
}

fn prepare(ctx: &Context, s: &Setup, gpu_slots: &[Tensor], queries: &[&str]) -> Prepared {
    let segs =
        joint_segments(&s.streams, queries, &table(Mask::Isolated), 1, true).expect("segments");
    let input_len: [usize; 5] = std::array::from_fn(|i| s.inputs[i].len());
    let tiles = TileList::build(&segs, HD, &input_len).expect("tiles");
    let qt = ctx
        .upload_u32("qtiles", &[tiles.qtiles.len()], &tiles.qtiles)
        .expect("qtiles");
    let kt = ctx
        .upload_u32("ktiles", &[tiles.ktiles.len()], &tiles.ktiles)
        .expect("ktiles");
    let out = ctx
        .zeros("out", &[(FUTURE + ACTION + VL) * HD], Dtype::F32)
        .expect("out");
    let tel = ctx
        .zeros("tel", &[tiles.tel_len(HEADS).max(1)], Dtype::F32)
        .expect("tel");
    let step = ctx.upload_u32("step", &[1], &[0]).expect("step");
    let fused = attention_gpu(
        ctx,
        &AttentionArgs {
            label: "bench",
            heads: HEADS,
            head_dim: D,
            inputs: std::array::from_fn(|i| Some(&gpu_slots[i])),
            out: &out,
            qtiles: &qt,
            ktiles: &kt,
            n_qtiles: tiles.n_qtiles,
            telemetry: Some(TelemetryOut {
                buffer: &tel,
                base: 0,
                step_stride: 0,
            }),
            step: Some(&step),
            hide_mask: 0,
            inject: None,
            kv_f16: false,
            split_steered: false,
            strategy: Default::default(),
        },
    )
    .expect("fused dispatch");
    // Naive: the same query rows against every key row (dense), masked.
    let host: [&[f32]; 5] = std::array::from_fn(|i| &s.inputs[i][..]);
    let dense = dense_from_segments(host, &segs, HD);
    let all_keys = all_key_rows(s);
    let kv = ctx
        .upload_f32("kv", &[all_keys.len()], &all_keys)
        .expect("kv");
    let q = ctx.upload_f32("q", &[dense.q.len()], &dense.q).expect("q");
    // Dense over all 573 keys: pad the mask to ALL columns (visible keys
    // first, the rest masked but still computed).
    let mut mask = vec![0u32; dense.nq * ALL];
    for i in 0..dense.nq {
        mask[i * ALL..i * ALL + dense.nk].copy_from_slice(&dense.mask[i * dense.nk..][..dense.nk]);
    }
    let m = ctx.upload_u32("mask", &[mask.len()], &mask).expect("mask");
    let scores = ctx
        .zeros("scores", &[HEADS * dense.nq * ALL], Dtype::F32)
        .expect("scores");
    let nout = ctx
        .zeros("naive out", &[dense.nq * HD], Dtype::F32)
        .expect("naive out");
    let naive = attention_naive_gpu(
        ctx,
        &NaiveArgs {
            q: &q,
            q_ld: HD,
            kv: &kv,
            k_ld: HD,
            v_off: ALL * HD,
            mask: &m,
            scores: &scores,
            out: &nout,
            nq: dense.nq,
            nk: ALL,
            heads: HEADS,
            head_dim: D,
        },
    )
    .expect("naive dispatches");
    Prepared {
        fused,
        naive,
        segs,
        tiles,
        _keep: vec![qt, kt, out, tel, step, kv, q, m, scores, nout],
    }
}

/// K rows then V rows of all 573 tokens (values do not matter for timing).
fn all_key_rows(s: &Setup) -> Vec<f32> {
    let mut v = Vec::with_capacity(2 * ALL * HD);
    for part in [HD, 2 * HD] {
        for (input, rows) in [(2, COND), (0, FUTURE), (1, ACTION), (3, VL)] {
            for r in 0..rows {
                v.extend_from_slice(&s.inputs[input][r * 3 * HD + part..][..HD]);
            }
        }
    }
    v
}

fn min_time(mut f: impl FnMut(), reps: usize) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
    }
    best
}

fn main() {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("attention bench: no adapter: {e}");
            return;
        }
    };
    let mut c = Criterion::default()
        .configure_from_args()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    let s = setup();
    let gpu_slots: Vec<Tensor> = s
        .inputs
        .iter()
        .enumerate()
        .map(|(i, v)| {
            ctx.upload_f32(&format!("input{i}"), &[v.len()], v)
                .expect("input")
        })
        .collect();
    let dense_flops = attention_flops((ALL * ALL) as u64, HEADS, D) as f64;
    let mut lines = Vec::new();
    for (name, queries) in [
        ("per-step", &["future", "action"][..]),
        ("once-per-call", &["vl", "condition"][..]),
    ] {
        let p = prepare(&ctx, &s, &gpu_slots, queries);
        let (exact, padded) = p.tiles.visited_pairs(0);
        let flops = attention_flops(exact, HEADS, D) as f64;
        ctx.run("warm", &p.fused).expect("warm");
        ctx.run("warm", &p.naive).expect("warm");
        let mut g = c.benchmark_group(format!("attention/{name}"));
        g.throughput(Throughput::Elements(flops as u64));
        g.bench_function("fused", |b| {
            b.iter(|| ctx.run("fused", &p.fused).expect("fused"))
        });
        g.bench_function("naive", |b| {
            b.iter(|| ctx.run("naive", &p.naive).expect("naive"))
        });
        g.finish();
        let t_fused = min_time(|| ctx.run("fused", &p.fused).expect("fused"), 3);
        let t_naive = min_time(|| ctx.run("naive", &p.naive).expect("naive"), 3);
        let host: [&[f32]; 5] = std::array::from_fn(|i| &s.inputs[i][..]);
        let mut out = vec![0.0f32; (FUTURE + ACTION + VL) * HD];
        let t_cpu = min_time(
            || {
                attention_cpu(host, &p.segs, HEADS, D, 0, None, 0, &mut out);
            },
            1,
        );
        lines.push(format!(
            "{name:<14} fused {:>9.2} ms ({:>6.2} GFLOP/s) | naive {:>9.2} ms (x{:.2} of fused) | cpu ref {:>9.1} ms | \
             visited FLOPs {:.3} of dense 573x573 ({:.3} counting padded tiles)",
            t_fused * 1e3,
            flops / t_fused / 1e9,
            t_naive * 1e3,
            t_naive / t_fused,
            t_cpu * 1e3,
            flops / dense_flops,
            attention_flops(padded, HEADS, D) as f64 / dense_flops,
        ));
    }
    c.final_summary();
    println!(
        "\nattention on {} (24 heads x 128; counts 120/240/21/192; best of 3)",
        ctx.describe()
    );
    for l in lines {
        println!("{l}");
    }
}
