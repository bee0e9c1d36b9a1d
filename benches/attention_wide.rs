//! The Wan2.2 VAE mid block's single-head attention (`attention_wide`) at
//! the paper encoder's shape: one frame of 320 x 384 pixels at the lowest
//! level, C = 640 channels, N = 20 x 24 = 480 pixels (4 C N^2 = 0.59 GFLOP).
//!
//! Prints one plain measurement first (median of a few runs, one dispatch
//! per submit, waited), then the criterion timing.
//!
//! `cargo bench --bench attention_wide`

use std::time::{Duration, Instant};

use criterion::Criterion;
use ewam::kernels::attention_wide::{attention_wide_gpu, WideArgs};
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::Context;

fn main() {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("attention_wide bench: no adapter: {e}");
            return;
        }
    };
    let (c, n) = (640usize, 480usize);
    let mut rng = SplitMix64::new(7);
    let data: Vec<f32> = (0..3 * c * n)
        .map(|_| (2.0 * rng.uniform() - 1.0) as f32)
        .collect();
    let qkv = ctx.upload_f32("qkv", &[3 * c, n], &data).expect("upload");
    let out = ctx.zeros("out", &[c, n], Dtype::F32).expect("zeros");
    let a = WideArgs {
        label: "vae.mid.attention",
        qkv: &qkv,
        out: &out,
        frames: 1,
        channels: c,
        pixels: n,
    };
    let d = attention_wide_gpu(&ctx, &a).expect("launch");
    let gflop = 4.0 * (c * n * n) as f64 / 1e9;
    let mut times = Vec::new();
    for i in 0..4 {
        let t = Instant::now();
        ctx.run("attention_wide", std::slice::from_ref(&d))
            .expect("run");
        if i > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(|x, y| x.total_cmp(y));
    let ms = times[times.len() / 2];
    println!(
        "attention_wide C={c} N={n} on {}: median {ms:.1} ms ({gflop:.2} GFLOP, {:.2} GFLOP/s)",
        ctx.describe(),
        gflop / ms * 1e3
    );
    let mut cr = Criterion::default()
        .sample_size(10)
        .measurement_time(Duration::from_secs(20))
        .configure_from_args();
    cr.bench_function("attention_wide/640x480", |b| {
        b.iter(|| {
            ctx.run("attention_wide", std::slice::from_ref(&d))
                .expect("run")
        })
    });
    cr.final_summary();
}
