//! `ewam bench-vl`: the Qwen3-VL front end's time, FLOPs and memory, apart
//! from the policy's (`ewam bench`): one synthetic camera image of the
//! preset's canvas and a fixed instruction, a warm-up call (pipelines
//! compiled), then `reps` measured calls (submit to completion, host
//! clock), min and median reported.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ewam_kernels::{Dtype, Error, Result};

use crate::context::Context;
use crate::models::qwen3vl::config::Qwen3VlConfig;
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

/// The random checkpoint of a preset in the cache, written on first use.
pub fn cached_checkpoint(dir: &Path, preset: &str, seed: u64, dtype: Dtype) -> Result<PathBuf> {
    let path = dir.join(format!("qwen3vl-{preset}-seed{seed}-{dtype}"));
    if crate::models::qwen3vl::weights::Checkpoint::open(&path).is_ok() {
        return Ok(path);
    }
    let cfg = Qwen3VlConfig::preset(preset)?;
    eprintln!(
        "bench-vl: writing a random `{preset}` Qwen3-VL checkpoint to {} (once)",
        path.display()
    );
    crate::models::qwen3vl::init::write_checkpoint(&cfg, seed, dtype, &path, true)?;
    Ok(path)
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
        host_peak_bytes: crate::bench::host_peak_bytes(),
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
