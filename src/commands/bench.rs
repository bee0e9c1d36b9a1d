//! `ewam bench`: chunk latency and where it goes.
//!
//! For each (batch, steps) configuration: a warm-up call (compiles every
//! pipeline), then `reps` measured calls; reports the minimum and median of
//! the chunk latency split into the once-per-call part (VL stream, text
//! context, condition frame, time embeddings) and the per-step part, the
//! per-kernel-family time of one step (GPU timestamps around every dispatch
//! where the adapter has them, else host timing of separate submits), the
//! dispatches, weight bytes and FLOPs of a step, achieved GFLOP/s and GB/s,
//! memory, and throughput. `--recompute` also measures the mode that
//! recomputes the cached rows every step, against the FLOP ratio.
//!
//! FLOP model (per step, per sample): every GEMM `2 M N K` of the step's
//! dispatches, plus attention `4 * pairs * heads * head_dim` over the
//! (query row, key row) pairs the tile lists visit (QK^T and PV), with the
//! same counts for the once-per-call part. Norms, rope, embeddings and the
//! flow update are bandwidth-bound and not counted as FLOPs.

use super::common::*;
use crate::cache::cache_dir;
use crate::context::{AdapterChoice, Context};
use crate::models::ewam::report::variants;
use crate::models::ewam::{AttentionMask, WeightFile};
use ewam_kernels::Dtype;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use ewam_kernels::attention::TileList;
use ewam_kernels::Family;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::models::ewam::call::CallOptions;
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{CallProfile, Engine, Plan, PlanOptions, Profile};
use crate::{Error, Result};

/// The paper's reference figures (appendix "Inference Latency and Real-Time
/// Deployment"): one RTX 5090, compiled PyTorch, bfloat16, batch 1.
pub const PAPER_REFERENCE: &[(usize, f64, f64)] = &[(5, 258.0, 41.2), (10, 464.0, 41.2)];
pub const PAPER_GPU: &str = "paper: 1x RTX 5090, torch.compile bf16, batch 1 (not ours)";

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub steps: Vec<usize>,
    pub batches: Vec<usize>,
    pub reps: usize,
    pub vl_tokens: usize,
    pub recompute: bool,
    pub progress: bool,
}

/// min / median of repeated measurements.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct Stat {
    pub min: f64,
    pub median: f64,
}

impl Stat {
    pub fn of(v: &[f64]) -> Stat {
        let mut s = v.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        let median = if s.is_empty() {
            0.0
        } else if s.len() % 2 == 1 {
            s[s.len() / 2]
        } else {
            (s[s.len() / 2 - 1] + s[s.len() / 2]) / 2.0
        };
        Stat {
            min: s.first().copied().unwrap_or(0.0),
            median,
        }
    }
}

/// Figures of one (batch, steps) configuration.
#[derive(Debug, Clone, Serialize)]
pub struct ConfigResult {
    pub batch: usize,
    pub steps: usize,
    pub recompute: bool,
    /// `asymmetric` or `bidirectional` (SPEC section 8).
    pub attention_mask: &'static str,
    /// Chunk latency, its once-per-call part and the per-step part (ms).
    pub chunk_ms: Stat,
    pub once_ms: Stat,
    pub step_ms: Stat,
    /// The tail after the last step: the phase head, the output checks and
    /// (post-trained models) the subtask decoder (ms).
    pub tail_ms: Stat,
    /// The subtask decoder's figures (models with one).
    pub subtask: Option<DecoderFigures>,
    /// Host time of a call spent encoding its command buffers (every
    /// dispatch is re-encoded per call: wgpu has no reusable command
    /// buffers); after the first buffer it overlaps the GPU's work.
    pub host_encode_ms: Stat,
    pub chunks_per_s: f64,
    /// Per-kernel-family time of one step (ms) and how it was measured.
    pub family_ms: BTreeMap<String, f64>,
    pub family_source: String,
    pub dispatches_per_step: usize,
    pub dispatches_once: usize,
    pub weight_bytes_per_step: u64,
    pub flops_per_step: f64,
    pub flops_once: f64,
    pub gflops_per_s: f64,
    pub weight_gb_per_s: f64,
    pub memory: Memory,
    /// Per kernel family, the kernel variants that ran (shader names).
    pub variants: BTreeMap<String, Vec<String>>,
    /// Share of the GEMM FLOPs (once and per step) executed on the matrix
    /// units, and of the attention launches.
    pub gemm_matrix_share: f64,
    pub attention_matrix_share: f64,
    /// The plan report of this configuration on the adapter it ran on
    /// (`ewam plan`'s block: dispatches, GEMM classes and their tiles).
    pub plan: crate::models::ewam::PlanReport,
}

/// The subtask decoder in a benchmarked call (SPEC section 12).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct DecoderFigures {
    /// Tokens every call decodes (`max_tokens`: ended samples are masked,
    /// not skipped).
    pub tokens: usize,
    /// The tail's time per token (min over the reps).
    pub ms_per_token: f64,
    /// FLOPs per token over the batch ([`crate::models::ewam::subtask::flops_per_token`]).
    pub flops_per_token: f64,
    /// Bytes of the head `E^T` (read once per token) as stored on the device.
    pub head_bytes: u64,
}

/// Device memory of a plan (bytes) and the process's peak resident memory.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Memory {
    pub weights: u64,
    pub activations: u64,
    pub caches: u64,
    pub device_total: u64,
    /// Peak resident set of this process (Linux `VmHWM`; on a software
    /// adapter this includes the "device" memory).
    pub host_peak: Option<u64>,
}

/// Everything `ewam bench` prints, for `--json`.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub adapter: String,
    pub model: String,
    pub weights_dtype: String,
    pub timing_source: String,
    pub results: Vec<ConfigResult>,
    pub paper_reference: Vec<BTreeMap<String, serde_json::Value>>,
}

/// FLOPs of a plan's once-per-call part and of one step for `inputs`.
pub fn flop_model(plan: &Plan, inputs: &Inputs) -> Result<(f64, f64)> {
    let gemm = |list: &[ewam_kernels::Dispatch]| list.iter().map(|d| d.flops as f64).sum::<f64>();
    let (once_d, step_d) = plan.dispatch_lists();
    let cfg = &plan.cfg;
    let width = (cfg.heads * cfg.head_dim) as f64;
    let pairs = |tl: &TileList| tl.visited_pairs(0).0 as f64;
    let tl = plan.tile_lists(inputs)?;
    let att = |p: f64| 4.0 * p * width;
    let layers = cfg.layers as f64;
    // The once-per-call VL pass (asymmetric mask; bidirectional: its rows
    // are in the joint attention) and the isolated condition pass attend in
    // every block, the last one for its telemetry; the condition frame's
    // cross-attention is skipped in the last block (its output is never read).
    let once_att = att(tl.vl.as_ref().map_or(0.0, pairs) + tl.cond.as_ref().map_or(0.0, pairs))
        * layers
        + tl.cross_cond
            .as_ref()
            .map_or(0.0, |t| att(pairs(t)) * (layers - 1.0));
    let step_att =
        att(pairs(&tl.joint)) * layers + tl.cross.as_ref().map_or(0.0, |t| att(pairs(t)) * layers);
    let (once, step) = (gemm(once_d) + once_att, gemm(step_d) + step_att);
    if plan.options.recompute {
        // The recomputed rows are inside the step list already (GEMMs); add
        // their attention.
        return Ok((gemm(once_d), step + once_att));
    }
    Ok((once, step))
}

/// Per-kernel-family time of one step (ms) and how it was measured: from
/// the per-dispatch timestamps of `dp`, or, without timestamps inside
/// passes, each family's dispatches submitted alone and host-timed.
fn family_split(
    plan: &Plan,
    ctx: &crate::Context,
    dp: &CallProfile,
) -> Result<(BTreeMap<String, f64>, String)> {
    let mut family_ms: BTreeMap<String, f64> = Family::ALL
        .iter()
        .map(|f| (f.name().to_string(), 0.0))
        .collect();
    let source = if dp.dispatches.is_empty() {
        // No timestamps inside passes: attributing the measured step time to
        // families by their share of FLOPs is not a measurement, so time each
        // family's dispatches alone.
        for (name, ms) in plan.family_host_times(ctx)? {
            family_ms.insert(name, ms);
        }
        "host timing around each family's dispatches, submitted alone".to_string()
    } else {
        for (_, fam, ms, is_step) in &dp.dispatches {
            if *is_step {
                *family_ms.entry(fam.name().to_string()).or_default() += ms;
            }
        }
        "GPU timestamps around every dispatch of one step".to_string()
    };
    Ok((family_ms, source))
}

/// The decoder's figures of a call of `batch` samples whose tail took
/// `tail_ms` (`None` without a decoder).
fn decoder_figures(engine: &Engine, batch: usize, tail_ms: f64) -> Option<DecoderFigures> {
    let cfg = engine.config();
    let c = cfg.subtask.as_ref()?;
    let head = engine
        .weights
        .opt(crate::models::ewam::config::SUBTASK_HEAD)
        .or_else(|| {
            engine
                .weights
                .opt(crate::models::ewam::config::SUBTASK_EMBED)
        })?;
    let vocab = head.dim_from_end(1);
    Some(DecoderFigures {
        tokens: c.max_tokens,
        ms_per_token: tail_ms / c.max_tokens as f64,
        flops_per_token: batch as f64
            * crate::models::ewam::subtask::flops_per_token(c, cfg.vl.dim, vocab),
        head_bytes: head.byte_size(),
    })
}

/// The benchmark's progress bar over `total` calls (hidden unless `show`).
fn progress_bar(total: u64, show: bool) -> Result<ProgressBar> {
    if !show {
        return Ok(ProgressBar::hidden());
    }
    let b = ProgressBar::new(total);
    b.set_style(
        ProgressStyle::with_template("bench {bar:30} {pos}/{len} calls {msg} [{elapsed_precise}]")
            .map_err(|e| Error::Internal(e.to_string()))?,
    );
    Ok(b)
}

/// Run the benchmark on a loaded engine.
pub fn run(engine: &Engine, opts: &BenchOptions) -> Result<BenchReport> {
    let cfg = engine.config().clone();
    let mut results = Vec::new();
    let modes: Vec<bool> = if opts.recompute {
        vec![false, true]
    } else {
        vec![false]
    };
    let total = (opts.batches.len() * opts.steps.len() * modes.len() * (opts.reps + 2)) as u64;
    let bar = progress_bar(total, opts.progress)?;
    let mut source = String::new();
    for &batch in &opts.batches {
        let inputs = Inputs::try_synthetic(&cfg, "bench", batch, opts.vl_tokens, 7)?;
        for &steps in &opts.steps {
            for &recompute in &modes {
                bar.set_message(format!(
                    "batch {batch}, {steps} steps{}",
                    if recompute { ", recompute" } else { "" }
                ));
                let call = CallOptions {
                    steps,
                    ..Default::default()
                };
                let shared = engine.plan(
                    engine.shape_for(&inputs, &call),
                    PlanOptions {
                        recompute,
                        ..Default::default()
                    },
                )?;
                let mut plan = shared
                    .lock()
                    .map_err(|_| Error::Internal("plan lock poisoned".into()))?;
                // Warm-up: compiles every pipeline.
                let t = Instant::now();
                plan.run(&engine.ctx, &inputs, &call)?;
                let warm = t.elapsed().as_secs_f64();
                bar.inc(1);
                // Long calls (the paper preset on a software adapter): fewer reps.
                let reps = if warm > 120.0 { 1 } else { opts.reps.max(1) };
                let mut profs: Vec<CallProfile> = Vec::new();
                for _ in 0..reps {
                    let (_, p) = plan.run_profiled(&engine.ctx, &inputs, &call, Profile::Passes)?;
                    profs.push(p);
                    bar.inc(1);
                }
                bar.inc((opts.reps.max(1) - reps) as u64);
                // Per-family split of one step from per-dispatch timestamps.
                let (_, dp) =
                    plan.run_profiled(&engine.ctx, &inputs, &call, Profile::Dispatches)?;
                bar.inc(1);
                let (family_ms, family_source) = family_split(&plan, &engine.ctx, &dp)?;
                source = profs
                    .first()
                    .and_then(|p| p.source)
                    .map_or("-".into(), |s| s.describe().to_string());
                let once: Vec<f64> = profs.iter().map(|p| p.once_ms).collect();
                let per_step: Vec<f64> = profs
                    .iter()
                    .map(|p| p.step_ms.iter().sum::<f64>() / steps as f64)
                    .collect();
                let chunk: Vec<f64> = profs.iter().map(|p| p.total_ms()).collect();
                let tail: Vec<f64> = profs.iter().map(|p| p.tail_ms).collect();
                let subtask = decoder_figures(engine, batch, Stat::of(&tail).min);
                let encode: Vec<f64> = profs.iter().map(|p| p.encode_ms).collect();
                let (flops_once, flops_step) = flop_model(&plan, &inputs)?;
                let (d_once, d_step, _) = plan.dispatch_counts();
                let wbytes: u64 = plan.dispatch_lists().1.iter().map(|d| d.weight_bytes).sum();
                let step_stat = Stat::of(&per_step);
                let chunk_stat = Stat::of(&chunk);
                let memory = Memory {
                    weights: engine.weights.bytes,
                    activations: plan.memory.temporaries + plan.memory.persistent,
                    caches: plan.memory.caches,
                    device_total: engine.weights.bytes + plan.device_bytes(),
                    host_peak: host_peak_bytes(),
                };
                let (once_d, step_d) = plan.dispatch_lists();
                let (variants, gemm_matrix_share, attention_matrix_share) =
                    variants(&[once_d, step_d]);
                let plan_report = crate::models::ewam::PlanReport::of(&plan, &engine.ctx, None);
                results.push(ConfigResult {
                    plan: plan_report,
                    variants,
                    gemm_matrix_share,
                    attention_matrix_share,
                    batch,
                    steps,
                    recompute,
                    attention_mask: cfg.attention_mask.name(),
                    chunk_ms: chunk_stat,
                    host_encode_ms: Stat::of(&encode),
                    once_ms: Stat::of(&once),
                    step_ms: step_stat,
                    tail_ms: Stat::of(&tail),
                    subtask,
                    chunks_per_s: batch as f64 / (chunk_stat.min / 1e3),
                    family_ms,
                    family_source,
                    dispatches_per_step: d_step,
                    dispatches_once: d_once,
                    weight_bytes_per_step: wbytes,
                    flops_per_step: flops_step,
                    flops_once,
                    gflops_per_s: flops_step / (step_stat.min / 1e3) / 1e9,
                    weight_gb_per_s: wbytes as f64 / (step_stat.min / 1e3) / 1e9,
                    memory,
                });
            }
        }
    }
    bar.finish_and_clear();
    let paper_reference = PAPER_REFERENCE
        .iter()
        .map(|&(steps, chunk, step)| {
            let mut m = BTreeMap::new();
            m.insert("gpu".into(), serde_json::Value::from(PAPER_GPU));
            m.insert("steps".into(), serde_json::Value::from(steps));
            m.insert("chunk_ms".into(), serde_json::Value::from(chunk));
            m.insert("step_ms".into(), serde_json::Value::from(step));
            m
        })
        .collect();
    Ok(BenchReport {
        adapter: engine.ctx.describe(),
        model: format!(
            "{} blocks, heads {}x{}, video {}/{}, action {}/{}, VL {}",
            cfg.layers,
            cfg.heads,
            cfg.head_dim,
            cfg.video.dim,
            cfg.video.ffn_dim,
            cfg.action.dim,
            cfg.action.ffn_dim,
            cfg.vl.dim
        ),
        weights_dtype: String::new(),
        timing_source: source,
        results,
        paper_reference,
    })
}

fn mib(b: u64) -> f64 {
    b as f64 / (1u64 << 20) as f64
}

/// The mode column: `cached` / `recompute` (asymmetric), `bidirect.`
/// (the bidirectional mask, where nothing is cached).
fn mode(c: &ConfigResult) -> &'static str {
    match (c.attention_mask, c.recompute) {
        ("bidirectional", _) => "bidirect.",
        (_, true) => "recompute",
        _ => "cached",
    }
}

/// The bidirectional mask against the asymmetric one, where both ran.
fn mask_comparison(r: &BenchReport) -> String {
    let mut s = String::new();
    let bidirectional = r
        .results
        .iter()
        .filter(|c| c.attention_mask == "bidirectional" && !c.recompute);
    for c in bidirectional {
        let Some(base) = r.results.iter().find(|b| {
            b.attention_mask == "asymmetric"
                && !b.recompute
                && b.batch == c.batch
                && b.steps == c.steps
        }) else {
            continue;
        };
        s.push_str(&format!(
            "\nmasks, batch {} steps {}: per-step time asymmetric / bidirectional = {:.1} / {:.1} ms = {:.3}; per-step FLOPs {:.2} / {:.2} GFLOP = {:.3}; once {:.1} / {:.1} ms ({:.2} / {:.2} GFLOP); chunk {:.1} / {:.1} ms\n",
            c.batch,
            c.steps,
            base.step_ms.min,
            c.step_ms.min,
            base.step_ms.min / c.step_ms.min,
            base.flops_per_step / 1e9,
            c.flops_per_step / 1e9,
            base.flops_per_step / c.flops_per_step,
            base.once_ms.min,
            c.once_ms.min,
            base.flops_once / 1e9,
            c.flops_once / 1e9,
            base.chunk_ms.min,
            c.chunk_ms.min,
        ));
    }
    s
}

/// The subtask decoder's time apart (post-trained models).
fn decoder_lines(r: &BenchReport, s: &mut String) {
    for c in &r.results {
        let Some(d) = &c.subtask else { continue };
        s.push_str(&format!(
            "
subtask decoder, batch {} steps {}: tail {:.1} ms min / {:.1} ms median (phase head, checks and {} greedy tokens) = {:.2} ms per token; {:.4} GFLOP and {:.2} MiB of head per token
",
            c.batch,
            c.steps,
            c.tail_ms.min,
            c.tail_ms.median,
            d.tokens,
            d.ms_per_token,
            d.flops_per_token / 1e9,
            mib(d.head_bytes)
        ));
    }
}

/// The report as printed tables.
pub fn render(r: &BenchReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "adapter: {}\nmodel:   {} ({} weights)\ntiming:  {}\n\n",
        r.adapter, r.model, r.weights_dtype, r.timing_source
    ));
    s.push_str(&format!(
        "{:>5} {:>5} {:>9} | {:>21} | {:>17} | {:>17} | {:>9}\n",
        "batch",
        "steps",
        "mode",
        "chunk ms (min / med)",
        "once ms (min/med)",
        "step ms (min/med)",
        "chunks/s"
    ));
    for c in &r.results {
        s.push_str(&format!(
            "{:>5} {:>5} {:>9} | {:>10.1} / {:>8.1} | {:>8.1} / {:>6.1} | {:>8.1} / {:>6.1} | {:>9.3}\n",
            c.batch,
            c.steps,
            mode(c),
            c.chunk_ms.min,
            c.chunk_ms.median,
            c.once_ms.min,
            c.once_ms.median,
            c.step_ms.min,
            c.step_ms.median,
            c.chunks_per_s
        ));
    }
    for (steps, chunk, step) in PAPER_REFERENCE {
        s.push_str(&format!("{:>5} {:>5} {:>9} | {:>10.1}            | {:>17} | {:>8.1}          | {:>9}   <- {PAPER_GPU}\n", 1, steps, "reference", chunk, "-", step, "-"));
    }
    s.push_str("\nper step: work, throughput, kernel families\n");
    for c in &r.results {
        let fam: Vec<String> = c
            .family_ms
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        s.push_str(&format!(
            "  batch {} steps {} {}: {} dispatches ({} once), {:.2} GFLOP ({:.2} once), {:.1} MiB weights read -> {:.2} GFLOP/s, {:.2} GB/s of weights\n    family ms: {} ({})\n",
            c.batch,
            c.steps,
            mode(c),
            c.dispatches_per_step,
            c.dispatches_once,
            c.flops_per_step / 1e9,
            c.flops_once / 1e9,
            mib(c.weight_bytes_per_step),
            c.gflops_per_s,
            c.weight_gb_per_s,
            fam.join(", "),
            c.family_source
        ));
        let var: Vec<String> = c
            .variants
            .iter()
            .map(|(k, v)| format!("{k}: {}", v.join("+")))
            .collect();
        s.push_str(&format!(
            "    kernels: {}; on the matrix units: {:.1}% of GEMM FLOPs, {:.1}% of attention launches\n",
            var.join(", "),
            100.0 * c.gemm_matrix_share,
            100.0 * c.attention_matrix_share
        ));
        s.push_str(&format!(
            "    host encoding of a call: {:.2} ms min / {:.2} ms median ({} command buffers, each submitted as soon as it is encoded)\n",
            c.host_encode_ms.min,
            c.host_encode_ms.median,
            c.steps + 1
        ));
    }
    s.push_str("\nmemory (MiB): weights / activations / caches / device total / host peak RSS\n");
    for c in &r.results {
        let m = c.memory;
        s.push_str(&format!(
            "  batch {} steps {} {}: {:.1} / {:.1} / {:.1} / {:.1} / {}\n",
            c.batch,
            c.steps,
            mode(c),
            mib(m.weights),
            mib(m.activations),
            mib(m.caches),
            mib(m.device_total),
            m.host_peak
                .map_or("-".to_string(), |b| format!("{:.1}", mib(b)))
        ));
    }
    s.push_str(&mask_comparison(r));
    decoder_lines(r, &mut s);
    // The cache comparison.
    for c in r.results.iter().filter(|c| c.recompute) {
        if let Some(base) = r.results.iter().find(|b| {
            !b.recompute
                && b.batch == c.batch
                && b.steps == c.steps
                && b.attention_mask == c.attention_mask
        }) {
            s.push_str(&format!(
                "\ncaches, batch {} steps {}: per-step time cached / recompute = {:.1} / {:.1} ms = {:.3}; FLOP ratio {:.3} ({:.2} / {:.2} GFLOP)\n",
                c.batch,
                c.steps,
                base.step_ms.min,
                c.step_ms.min,
                base.step_ms.min / c.step_ms.min,
                base.flops_per_step / c.flops_per_step,
                base.flops_per_step / 1e9,
                c.flops_per_step / 1e9
            ));
        }
    }
    s
}

impl Plan {
    /// Without timestamps inside passes: each family's dispatches of one step
    /// submitted alone, host-timed (ms), with the step's tables in place.
    pub fn family_host_times(&self, ctx: &crate::Context) -> Result<Vec<(String, f64)>> {
        let mut out = Vec::new();
        for fam in Family::ALL {
            let list: Vec<&ewam_kernels::Dispatch> =
                self.step.iter().filter(|d| d.family == fam).collect();
            let t = Instant::now();
            let mut enc = ctx.encoder("family");
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("family"),
                    timestamp_writes: None,
                });
                for d in &list {
                    d.record(&mut pass);
                }
            }
            ctx.submit_wait("family", enc)?;
            out.push((fam.name().to_string(), t.elapsed().as_secs_f64() * 1e3));
        }
        Ok(out)
    }
}

/// Arguments of `ewam bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// small or paper (random weights, cached like the demo's).
    #[arg(long, default_value = "small", conflicts_with = "weights")]
    pub preset: String,
    /// Benchmark this weights file instead of a preset.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Flow steps, comma-separated.
    #[arg(long, default_value = "5", value_delimiter = ',')]
    pub steps: Vec<usize>,
    /// Batch sizes, comma-separated.
    #[arg(long, default_value = "1", value_delimiter = ',')]
    pub batch: Vec<usize>,
    /// Weight dtype of the preset (default: bf16 for paper, f32 otherwise).
    #[arg(long)]
    pub dtype: Option<String>,
    /// Measured repetitions after the warm-up (min and median reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// VL tokens per sample of the synthetic observation.
    #[arg(long, default_value_t = 192)]
    pub vl_tokens: usize,
    /// Also measure recomputing the cached rows every step.
    #[arg(long)]
    pub recompute: bool,
    /// The joint-attention mask to run the weights under (default: the
    /// weights' own); `both` measures the asymmetric and the bidirectional
    /// mask (SPEC section 8) on one upload and compares their per-step cost.
    #[arg(long, value_parser = ["asymmetric", "bidirectional", "both"], conflicts_with = "bundle")]
    pub attention_mask: Option<String>,
    /// Write every figure as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Replace an existing regular file at --json.
    #[arg(long)]
    pub force: bool,
    /// Where preset weights are cached (as for the demo).
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
    /// Scan the weights for NaN/Inf at load (as `ewam check-weights`).
    #[arg(long)]
    pub check_weights: bool,
    /// Also measure the preset's Qwen3-VL front end (its random checkpoint,
    /// cached), reported apart from the policy (as `ewam bench-vl`).
    #[arg(long, conflicts_with = "weights")]
    pub vl: bool,
    /// Benchmark a bundle (SPEC section 11): its policy as above, then
    /// the front end's parts apart (VAE encode, Qwen3-VL, the whole
    /// one-submission call, a profiled split, the future decode).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "vl", "preset", "dtype", "cache"])]
    pub bundle: Option<PathBuf>,
}

/// The policy's benchmark under each of `masks` (one report; `own` is
/// switched between them, a bundle's engine runs its own mask).
fn run_masks(
    be: Option<&crate::pipeline::BundleEngine>,
    mut own: Option<&mut Engine>,
    masks: &[AttentionMask],
    opts: &BenchOptions,
) -> Result<BenchReport> {
    let mut report: Option<BenchReport> = None;
    for &mask in masks {
        let engine: &Engine = match (be, own.as_deref_mut()) {
            (Some(be), _) => be.engine(),
            (None, Some(e)) => {
                e.set_attention_mask(mask);
                e
            }
            (None, None) => return Err(Error::Internal("bench without an engine".into())),
        };
        let r = run(engine, opts)?;
        match &mut report {
            None => report = Some(r),
            Some(all) => all.results.extend(r.results),
        }
    }
    report.ok_or_else(|| Error::Internal("bench ran no mask".into()))
}

/// `ewam bench` (with `--bundle`, the front end's parts after the policy's report).
pub fn run_command(choice: &AdapterChoice, a: BenchArgs) -> Result<()> {
    let BenchArgs {
        preset,
        weights,
        steps,
        batch,
        dtype,
        reps,
        vl_tokens,
        recompute,
        attention_mask,
        json,
        force,
        cache,
        check_weights,
        vl,
        bundle,
    } = a;
    if steps.contains(&0) || batch.contains(&0) {
        return Err(Error::arg(
            "bench",
            "--steps/--batch",
            "every value must be >= 1",
        ));
    }
    if let Some(j) = &json {
        let bundle_files = bundle
            .as_deref()
            .map(crate::bundle::input_files)
            .unwrap_or_default();
        let mut inputs: Vec<(&str, &std::path::Path)> =
            weights.iter().map(|w| ("--weights", w.as_path())).collect();
        inputs.extend(bundle_files.iter().map(|f| ("--bundle", f.as_path())));
        check_out("bench", "--json", j, force, &inputs)?;
    }
    let be = match &bundle {
        Some(d) => Some(crate::pipeline::BundleEngine::open(
            Context::with_choice(choice)?,
            d,
            true,
        )?),
        None => None,
    };
    let path = match &bundle {
        Some(d) => d.join(crate::bundle::POLICY_FILE),
        None => preset_weights("bench", &preset, weights, dtype, cache.clone())?,
    };
    let file = WeightFile::open(&path)?;
    if check_weights {
        crate::files::finite::check(&file)?;
    }
    let text_len = if file.config().video.cross_attn {
        crate::models::ewam::io::SYNTHETIC_TEXT_LEN
    } else {
        0
    };
    check_sizes(file.config(), "bench", &batch, vl_tokens, text_len, &steps)?;
    let wdtype = file
        .tensors()
        .iter()
        .map(|t| t.dtype)
        .max_by_key(|d| d.size())
        .unwrap_or(Dtype::F32);
    let mut own = match &be {
        Some(_) => None,
        None => Some(Engine::new(Context::with_choice(choice)?, &file, true)?),
    };
    let masks = match attention_mask.as_deref() {
        None => vec![file.config().attention_mask],
        Some("both") => vec![AttentionMask::Asymmetric, AttentionMask::Bidirectional],
        Some(m) => vec![AttentionMask::parse(m).ok_or_else(|| {
            Error::arg(
                "bench",
                "--attention-mask",
                format!("`{m}`: expected asymmetric, bidirectional or both"),
            )
        })?],
    };
    let opts = super::bench::BenchOptions {
        steps,
        batches: batch,
        reps,
        vl_tokens,
        recompute,
        progress: true,
    };
    let first_steps = opts.steps[0];
    let mut report = run_masks(be.as_ref(), own.as_mut(), &masks, &opts)?;
    let engine = match (&be, &own) {
        (Some(be), _) => be.engine(),
        (None, Some(e)) => e,
        (None, None) => return Err(Error::Internal("bench without an engine".into())),
    };
    report.weights_dtype = wdtype.name().to_string();
    print!("{}", super::bench::render(&report));
    if vl {
        let dir = crate::cache::cached_checkpoint(&cache_dir(cache), &preset, 0, wdtype)?;
        let b = super::bench_vl::run(&engine.ctx, &dir, [320, 384], reps)?;
        print!("\n{}", super::bench_vl::render(&b));
    }
    let front = match &be {
        Some(be) => {
            let b = super::bench_bundle::run(be, first_steps, reps)?;
            print!("\n{}", super::bench_bundle::render(&b));
            Some(b)
        }
        None => None,
    };
    if let Some(j) = json {
        let text = match &front {
            None => serde_json::to_string_pretty(&report),
            Some(f) => serde_json::to_string_pretty(
                &serde_json::json!({ "policy": &report, "front_end": f }),
            ),
        }
        .map_err(|e| Error::Internal(e.to_string()))?;
        crate::files::stfile::write_atomic(&j, text.as_bytes())?;
        eprintln!("wrote {}", j.display());
    }
    Ok(())
}
