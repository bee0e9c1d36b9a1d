//! GEMM at the model's shapes: GPU (every strategy worth comparing) and the
//! CPU reference side by side, in GFLOP/s.
//!
//! M in {21 action tokens, 240 future-video tokens, 360 video tokens} and
//! batch 8 of those; K, N from {1024, 2048, 3072, 14336}; plus the
//! (384 x 1024) x (1024 x 4096) reference shape. On a software adapter the
//! default set stops at 4096-wide layers (a 14336-wide batch-8 GEMM takes
//! minutes there); `EWAM_BENCH_FULL=1` runs everything. The CPU reference is
//! timed only up to 2 GFLOP per call.
//!
//! `cargo bench --bench gemm` (a criterion filter selects shapes: `-- '21x|384x'`).

use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput};
use ewam::kernels::gemm::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::Context;

struct Shape {
    m: usize,
    n: usize,
    k: usize,
}

fn shapes(software: bool) -> Vec<Shape> {
    let full = std::env::var("EWAM_BENCH_FULL").is_ok_and(|v| v == "1");
    let mut v = vec![Shape {
        m: 384,
        n: 4096,
        k: 1024,
    }];
    let ms = [21, 240, 360, 8 * 21, 8 * 240, 8 * 360];
    let nk = [
        (1024, 1024),
        (4096, 1024),
        (1024, 4096),
        (3072, 2048),
        (3072, 3072),
        (14336, 3072),
        (3072, 14336),
    ];
    for &m in &ms {
        for &(n, k) in &nk {
            let flops = 2.0 * (m * n * k) as f64;
            if full || !software || (n.max(k) <= 4096 && flops <= 30e9) {
                v.push(Shape { m, n, k });
            }
        }
    }
    v
}

fn main() {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("gemm bench: no adapter: {e}");
            return;
        }
    };
    let mut c = Criterion::default()
        .configure_from_args()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    let adapter = ctx.describe();
    let mut table = Vec::new();
    let mut rng = SplitMix64::new(5);
    // The criterion filter (a regex); `a|b` alternatives are honoured here too.
    let filters: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .flat_map(|a| a.split('|').map(str::to_string).collect::<Vec<_>>())
        .collect();
    for s in shapes(ctx.is_software()) {
        let (m, n, k) = (s.m, s.n, s.k);
        let flops = 2.0 * (m * n * k) as f64;
        let name = format!("{m}x{n}x{k}");
        if !filters.is_empty()
            && !filters
                .iter()
                .any(|f| format!("gemm/{name}").contains(f.as_str()))
        {
            continue;
        }
        let x = rng.uniform_f32(m * k, -1.0, 1.0);
        let w = rng.uniform_f32(n * k, -1.0, 1.0);
        let xt = ctx.upload_f32("x", &[m, k], &x).expect("upload x");
        let yt = ctx.zeros("y", &[m, n], Dtype::F32).expect("alloc y");
        let mut group = c.benchmark_group(format!("gemm/{name}"));
        group.throughput(Throughput::Elements(flops as u64));
        let mut row = vec![name.clone()];
        for dt in [Dtype::F32, Dtype::BF16] {
            let wt = ctx.upload("w", &[n, k], dt, &w).expect("upload w");
            let args = GemmArgs::new("bench", &xt, &wt, &yt, m);
            let strategy = auto_strategy(&ctx, m, n, k);
            let d = gemm_gpu(&ctx, &args).expect("gemm dispatches");
            ctx.run("warm", &d).expect("warm-up");
            group.bench_function(BenchmarkId::new(format!("gpu-{dt}"), ""), |b| {
                b.iter(|| ctx.run("gemm", &d).expect("gemm"))
            });
            let best = min_time(|| ctx.run("gemm", &d).expect("gemm"), 3);
            row.push(format!("{:.2}", flops / best / 1e9));
            if dt == Dtype::F32 {
                row.push(format!("{strategy:?}").chars().take(24).collect());
            }
        }
        if flops <= 2e9 {
            let mut y = vec![0.0f32; m * n];
            let t = min_time(
                || {
                    gemm_cpu(
                        &x,
                        RowMap::dense(k),
                        &w,
                        None,
                        &mut y,
                        RowMap::dense(n),
                        m,
                        n,
                        k,
                        Activation::None,
                        Output::Store,
                        None,
                    )
                },
                1,
            );
            row.push(format!("{:.2}", flops / t / 1e9));
        } else {
            row.push("-".into());
        }
        group.finish();
        table.push(row);
    }
    c.final_summary();
    println!("\nGEMM GFLOP/s on {adapter} (GPU: best of 3 after warm-up; CPU reference: f64-accumulating scalar loop)");
    println!(
        "{:<18} {:>12} {:<24} {:>12} {:>10}",
        "MxNxK", "gpu f32", "strategy", "gpu bf16", "cpu ref"
    );
    for r in table {
        println!(
            "{:<18} {:>12} {:<24} {:>12} {:>10}",
            r[0], r[1], r[2], r[3], r[4]
        );
    }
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
