//! The implicit-GEMM 2-D convolution at the Wan2.2 VAE encoder's first
//! stage: a 3x3 pad-1 conv 160 -> 160 channels over a 160 x 192 frame (the
//! 320 x 384 canvas after the 2x2 patchify), bf16 weights with bias, K =
//! 1440, 14.2 GFLOP.
//!
//! Prints one plain measurement per kernel variant first (median of 3 runs
//! after a warm-up, one dispatch per submit, waited), with the FLOPs and the
//! rate, then the criterion timing of the variant the adapter picks.
//!
//! `cargo bench --bench conv2d` (`CONV_HW=HxW`, `CONV_C=Cin,Cout` for
//! another shape)

use std::time::{Duration, Instant};

use criterion::Criterion;
use ewam::kernels::conv2d::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dispatch, Dtype, Tensor};
use ewam::Context;

/// `a x b` or `a,b` from an environment variable, else the default.
fn pair(var: &str, sep: char, default: (usize, usize)) -> (usize, usize) {
    std::env::var(var)
        .ok()
        .and_then(|v| {
            let (a, b) = v.split_once(sep)?;
            Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
        })
        .filter(|&(a, b)| a > 0 && b > 0)
        .unwrap_or(default)
}

/// The launch and the tensors it binds (kept alive with the dispatch).
struct Setup {
    _t: Vec<Tensor>,
    d: Dispatch,
    s: ConvShape,
}

fn setup(ctx: &Context, cin: usize, cout: usize, h: usize, w: usize, v: Variant) -> Setup {
    let mut rng = SplitMix64::new(3);
    let x = ctx
        .upload_f32(
            "x",
            &[1, cin, h, w],
            &rng.uniform_f32(cin * h * w, -1.0, 1.0),
        )
        .expect("x");
    let wt = ctx
        .upload(
            "w",
            &[cout, cin, 3, 3],
            Dtype::BF16,
            &rng.uniform_f32(cout * cin * 9, -0.05, 0.05),
        )
        .expect("w");
    let b = ctx
        .upload_f32("b", &[cout], &rng.uniform_f32(cout, -0.1, 0.1))
        .expect("b");
    let y = ctx.zeros("y", &[1, cout, h, w], Dtype::F32).expect("y");
    let mut a = Conv2dArgs::new("bench", &x, &wt, &y, 1, h, w, Geometry::Same3x3);
    a.bias = Some(&b);
    a.variant = v;
    let d = conv2d_gpu(ctx, &a).expect("launch");
    Setup {
        s: a.shape,
        d,
        _t: vec![x, wt, b, y],
    }
}

/// Median wall time of `n` waited single-dispatch runs (after one warm-up).
fn measure(ctx: &Context, d: &Dispatch, n: usize) -> Duration {
    ctx.run("warm-up", std::slice::from_ref(d)).expect("run");
    let mut t: Vec<Duration> = (0..n)
        .map(|_| {
            let t0 = Instant::now();
            ctx.run("conv2d", std::slice::from_ref(d)).expect("run");
            t0.elapsed()
        })
        .collect();
    t.sort();
    t[n / 2]
}

fn main() {
    let ctx = match Context::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("skipping the conv2d bench: no adapter: {e}");
            return;
        }
    };
    let (h, w) = pair("CONV_HW", 'x', (160, 192));
    let (cin, cout) = pair("CONV_C", ',', (160, 160));
    println!("adapter: {}", ctx.describe());
    let auto = auto_variant(&ctx);
    let mut vs = vec![Variant::Tiled];
    if ewam::kernels::gpu::subgroup_available(&ctx) {
        vs.push(Variant::Subgroup);
    }
    for v in vs {
        let st = setup(&ctx, cin, cout, h, w, v);
        let t = measure(&ctx, &st.d, 3);
        let flops = st.s.flops() as f64;
        println!(
            "conv2d 3x3 pad 1 {cin} -> {cout} at {h} x {w}, bf16 weights, K = {}, {v:?}{}: {:9.2} ms  ({:.2} GFLOP, {:.1} GFLOP/s)",
            st.s.k(),
            if v == auto { " (auto)" } else { "" },
            t.as_secs_f64() * 1e3,
            flops / 1e9,
            flops / t.as_secs_f64() / 1e9
        );
    }
    let st = setup(&ctx, cin, cout, h, w, Variant::Auto);
    let mut c = Criterion::default()
        .sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .configure_from_args();
    c.bench_function(&format!("conv2d 3x3 {cin}->{cout} {h}x{w}"), |b| {
        b.iter(|| ctx.run("conv2d", std::slice::from_ref(&st.d)).expect("run"))
    });
    c.final_summary();
}
