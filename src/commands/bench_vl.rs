//! `ewam bench-vl`: the Qwen3-VL front end's time, FLOPs and memory, apart
//! from the policy's (`ewam bench`): one synthetic camera image of the
//! preset's canvas and a fixed instruction, a warm-up call (pipelines
//! compiled), then `reps` measured calls (submit to completion, host
//! clock), min and median reported.

use super::common::*;
use crate::cache::cache_dir;
use crate::context::AdapterChoice;
use std::path::{Path, PathBuf};
use std::time::Instant;

use ewam_kernels::{Error, Result};

use crate::context::Context;
use crate::models::qwen3vl::engine::VlEngine;

/// The instruction every measured call uses.
pub const INSTRUCTION: &str = "pick up the red block and place it in the bowl";

/// One run's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VlBench {
    pub adapter: String,
    pub checkpoint: String,
    pub image: [usize; 2],
    pub tokens: usize,
    pub image_tokens: usize,
    pub patches: usize,
    /// FLOPs of one call (sum over its launches; a multiply-add is 2).
    pub flops: f64,
    pub dispatches: usize,
    pub plan_build_ms: f64,
    pub min_ms: f64,
    pub median_ms: f64,
    pub weight_bytes: u64,
    pub persistent_bytes: u64,
    pub temporary_bytes: u64,
    pub host_peak_bytes: Option<u64>,
}

/// Measure one checkpoint on `ctx` with an `h x w` image.
pub fn run(ctx: &Context, dir: &Path, size: [usize; 2], reps: usize) -> Result<VlBench> {
    if reps == 0 {
        return Err(Error::arg("bench-vl", "--reps", "must be >= 1"));
    }
    let engine = VlEngine::open(ctx, dir, true)?;
    let req = engine.prepare(
        &[crate::images::gradient_image(size[0], size[1])?],
        INSTRUCTION,
    )?;
    let t0 = Instant::now();
    let plan = engine.plan(ctx, &req.shape)?;
    let plan_build_ms = t0.elapsed().as_secs_f64() * 1e3;
    let plan = plan
        .lock()
        .map_err(|_| Error::Internal("VL plan lock poisoned".into()))?;
    let mut times = Vec::with_capacity(reps);
    for i in 0..=reps {
        plan.upload(ctx, &engine.cfg, &req)?;
        let t = Instant::now();
        ctx.run("qwen3-vl bench", plan.dispatches())?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let mem = plan.memory();
    Ok(VlBench {
        adapter: ctx.describe(),
        checkpoint: dir.display().to_string(),
        image: size,
        tokens: req.prompt.ids.len(),
        image_tokens: req.prompt.image_mask.iter().filter(|&&m| m).count(),
        patches: req.shape.patches(),
        flops: plan.dispatches().iter().map(|d| d.flops as f64).sum(),
        dispatches: plan.dispatches().len(),
        plan_build_ms,
        min_ms: times[0],
        median_ms: times[times.len() / 2],
        weight_bytes: engine.weight_bytes,
        persistent_bytes: mem.persistent,
        temporary_bytes: mem.temporaries,
        host_peak_bytes: super::common::host_peak_bytes(),
    })
}

/// The report as text.
pub fn render(b: &VlBench) -> String {
    let mib = |x: u64| x as f64 / (1u64 << 20) as f64;
    let mut s = String::new();
    s += &format!("Qwen3-VL front end: {}\n", b.checkpoint);
    s += &format!("adapter: {}\n", b.adapter);
    s += &format!(
        "image {}x{} -> {} patches, {} image tokens; prompt {} tokens\n",
        b.image[0], b.image[1], b.patches, b.image_tokens, b.tokens
    );
    s += &format!(
        "call: min {:.1} ms, median {:.1} ms ({} launches, {:.2} GFLOP, {:.1} GFLOP/s at the median)\n",
        b.min_ms,
        b.median_ms,
        b.dispatches,
        b.flops / 1e9,
        b.flops / 1e6 / b.median_ms.max(1e-9)
    );
    s += &format!("plan build: {:.0} ms\n", b.plan_build_ms);
    s += &format!(
        "device memory: weights {:.1} MiB, persistent {:.1} MiB, temporaries {:.1} MiB\n",
        mib(b.weight_bytes),
        mib(b.persistent_bytes),
        mib(b.temporary_bytes)
    );
    if let Some(p) = b.host_peak_bytes {
        s += &format!("host peak resident memory: {:.0} MiB\n", mib(p));
    }
    s
}

/// Arguments of `ewam bench-vl`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchVlArgs {
    /// tiny, small or paper (Qwen3-VL-2B), random weights.
    #[arg(long, default_value = "small", conflicts_with = "vl")]
    pub preset: String,
    /// Benchmark this checkpoint directory instead of a preset.
    #[arg(long, value_name = "DIR")]
    pub vl: Option<PathBuf>,
    /// Camera image height and width (the paper's canvas: 320 x 384).
    #[arg(long, default_value_t = 320)]
    pub height: usize,
    #[arg(long, default_value_t = 384)]
    pub width: usize,
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Weight dtype of the preset (default: bf16 for paper, f32 otherwise).
    #[arg(long)]
    pub dtype: Option<String>,
    /// Where preset checkpoints are cached.
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
    /// Write the figures as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Replace an existing regular file at --json.
    #[arg(long)]
    pub force: bool,
}

/// `ewam bench-vl`.
pub fn run_command(choice: &AdapterChoice, a: &BenchVlArgs) -> Result<()> {
    if let Some(j) = &a.json {
        check_out("bench-vl", "--json", j, a.force, &[])?;
    }
    let dir = match &a.vl {
        Some(d) => d.clone(),
        None => {
            let dtype = preset_dtype("bench-vl", &a.preset, a.dtype.as_deref())?;
            crate::cache::cached_checkpoint(&cache_dir(a.cache.clone()), &a.preset, 0, dtype)?
        }
    };
    let ctx = Context::with_choice(choice)?;
    let b = super::bench_vl::run(&ctx, &dir, [a.height, a.width], a.reps)?;
    print!("{}", super::bench_vl::render(&b));
    if let Some(j) = &a.json {
        let text = serde_json::to_string_pretty(&b).map_err(|e| Error::Internal(e.to_string()))?;
        crate::files::stfile::write_atomic(j, text.as_bytes())?;
    }
    Ok(())
}
