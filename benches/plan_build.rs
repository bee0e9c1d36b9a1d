//! Plan-build benchmark (not a test): loads a preset's random weights (cached
//! on disk like the demo's), then builds the plan of one call shape and prints
//! the build time, the plan's device memory and the process's peak resident
//! memory during the build.
//!
//! ```sh
//! cargo bench --bench plan_build -- [--preset small|paper] [--dtype bf16] [--batch 1]
//!     [--vl-tokens 192] [--reps 3]
//! ```
//!
//! The peak is read from `VmHWM` after resetting it through
//! `/proc/self/clear_refs` once the weights are uploaded, so it covers the
//! plan build alone (plus the resident weights); elsewhere it is reported as
//! unavailable.

use std::time::Instant;

use ewam::context::Context;
use ewam::models::ewam::WeightFile;
use ewam::{Engine, PlanOptions, PlanShape};
use ewam_kernels::Dtype;

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
        .unwrap_or_else(|| default.to_string())
}

fn status_kib(field: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(field))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn main() -> ewam::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let preset = arg(&args, "--preset", "small");
    let dtype = Dtype::parse_weight(&arg(&args, "--dtype", "f32"))?;
    let batch: usize = arg(&args, "--batch", "1").parse().unwrap_or(1);
    let vl_tokens: usize = arg(&args, "--vl-tokens", "192").parse().unwrap_or(192);
    let reps: usize = arg(&args, "--reps", "3").parse().unwrap_or(3);
    let dir = ewam::cache::cache_dir(None);
    let path = ewam::cache::cached_weights(&dir, &preset, 0, dtype)?;
    let file = WeightFile::open(&path)?;
    let ctx = Context::new()?;
    let adapter = ctx.describe();
    let engine = Engine::new(ctx, &file, false)?;
    let shape = PlanShape {
        batch,
        vl_tokens,
        text_len: 0,
        max_steps: ewam::DEFAULT_MAX_STEPS,
    };
    println!("plan build: preset {preset} ({dtype}), batch {batch}, {vl_tokens} VL tokens");
    println!("adapter: {adapter}");
    let rss0 = status_kib("VmRSS:");
    let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
    let mut times = Vec::new();
    let mut bytes = 0;
    for r in 0..reps.max(1) {
        // A fresh engine-level cache each time: the plan is dropped at the end
        // of the iteration, so every repetition builds from scratch.
        let t = Instant::now();
        let plan = engine.build_plan(shape, PlanOptions::default())?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        bytes = plan.device_bytes();
        println!("  build {r}: {:.1} ms", times[r]);
    }
    times.sort_by(|a, b| a.total_cmp(b));
    println!(
        "build time: min {:.1} ms, median {:.1} ms over {} builds",
        times[0],
        times[times.len() / 2],
        times.len()
    );
    println!(
        "plan device memory (activations, caches, tables): {:.1} MiB",
        bytes as f64 / (1 << 20) as f64
    );
    match (reset, rss0, status_kib("VmHWM:")) {
        (true, Some(before), Some(peak)) => println!(
            "host resident: {:.1} MiB before the builds, peak {:.1} MiB during them (+{:.1} MiB)",
            before as f64 / 1024.0,
            peak as f64 / 1024.0,
            peak.saturating_sub(before) as f64 / 1024.0
        ),
        _ => println!("host peak resident memory: unavailable on this OS"),
    }
    Ok(())
}
