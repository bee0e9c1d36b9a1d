//! GQA attention with per-row key ranges at Qwen3-VL-2B's text shape: 16
//! query heads and 8 K/V heads of 128, Q/K/V as column blocks of one fused
//! qkv row buffer, causal over `m = n` rows (256 by default) and
//! block-diagonal (the vision tower: images of 64 rows, 16 heads of 64).
//!
//! Prints one plain measurement per case first (median of a few runs, one
//! dispatch per submit, waited: what one layer's attention costs on this
//! adapter), with the FLOPs the kernel visits, then the criterion timings.
//!
//! `cargo bench --bench attention_gqa` (`GQA_ROWS=N` for another row count)

use std::time::{Duration, Instant};

use criterion::Criterion;
use ewam::kernels::attention_gqa::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dispatch, RowMap, Tensor};
use ewam::Context;

struct Shape {
    name: &'static str,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    ranges: Vec<u32>,
}

/// The launch's tensors (kept alive with the dispatch).
struct Launch {
    _qkv: Tensor,
    _out: Tensor,
    _ranges: Tensor,
    d: Dispatch,
    flops: u64,
}

fn launch(ctx: &Context, s: &Shape) -> Launch {
    let m = s.ranges.len() / 2;
    let (qw, kw) = (s.heads * s.head_dim, s.kv_heads * s.head_dim);
    let ld = qw + 2 * kw;
    let mut rng = SplitMix64::new(5);
    let qkv = ctx
        .upload_f32("qkv", &[m, ld], &rng.uniform_f32(m * ld, -1.0, 1.0))
        .expect("upload qkv");
    let out = ctx
        .zeros("out", &[m, qw], ewam::kernels::Dtype::F32)
        .expect("out");
    let rt = ctx
        .upload_u32("ranges", &[m, 2], &s.ranges)
        .expect("ranges");
    let rows = RowMap::dense(ld);
    let a = GqaArgs {
        label: s.name,
        q: (&qkv, rows),
        k: (&qkv, rows),
        v: (&qkv, rows),
        out: (&out, RowMap::dense(qw)),
        cols: Cols {
            q: 0,
            k: qw,
            v: qw + kw,
            out: 0,
        },
        m,
        n_keys: m,
        heads: s.heads,
        kv_heads: s.kv_heads,
        head_dim: s.head_dim,
        ranges: &rt,
        scale: 1.0 / (s.head_dim as f32).sqrt(),
    };
    let d = attention_gqa_gpu(ctx, &a).expect("launch");
    Launch {
        flops: visited_flops(&s.ranges, s.heads, s.head_dim),
        _qkv: qkv,
        _out: out,
        _ranges: rt,
        d,
    }
}

/// Median wall time of `n` waited single-dispatch runs (after one warm-up).
fn measure(ctx: &Context, d: &Dispatch, n: usize) -> Duration {
    ctx.run("warm-up", std::slice::from_ref(d)).expect("run");
    let mut t: Vec<Duration> = (0..n)
        .map(|_| {
            let t0 = Instant::now();
            ctx.run("gqa", std::slice::from_ref(d)).expect("run");
            t0.elapsed()
        })
        .collect();
    t.sort();
    t[n / 2]
}

/// Query rows (= keys): `GQA_ROWS`, else 256.
fn rows_arg() -> usize {
    std::env::var("GQA_ROWS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&m| m > 0)
        .unwrap_or(256)
}

fn main() {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("skipping the attention_gqa bench: no adapter: {e}");
            return;
        }
    };
    let m = rows_arg();
    let shapes = [
        Shape {
            name: "text 16/8 x 128 causal",
            heads: 16,
            kv_heads: 8,
            head_dim: 128,
            ranges: causal_ranges(m),
        },
        Shape {
            name: "vision 16/16 x 64 blocks of 64",
            heads: 16,
            kv_heads: 16,
            head_dim: 64,
            ranges: block_ranges(
                &(0..m)
                    .step_by(64)
                    .map(|s| (m - s).min(64))
                    .collect::<Vec<_>>(),
            ),
        },
    ];
    println!("adapter: {}", ctx.describe());
    let launches: Vec<Launch> = shapes.iter().map(|s| launch(&ctx, s)).collect();
    for (s, l) in shapes.iter().zip(&launches) {
        let t = measure(&ctx, &l.d, 7);
        println!(
            "{:<34} m = n = {m}: {:8.2} ms  ({:.2} GFLOP visited, {:.1} GFLOP/s)",
            s.name,
            t.as_secs_f64() * 1e3,
            l.flops as f64 / 1e9,
            l.flops as f64 / t.as_secs_f64() / 1e9
        );
    }
    let mut c = Criterion::default()
        .sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();
    for (s, l) in shapes.iter().zip(&launches) {
        c.bench_function(&format!("attention_gqa {} m={m}", s.name), |b| {
            b.iter(|| ctx.run("gqa", std::slice::from_ref(&l.d)).expect("run"))
        });
    }
    c.final_summary();
}
