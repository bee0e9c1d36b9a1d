//! The `ewam` command line: one file per command, its clap arguments beside
//! its body. The library never imports this folder; `src/main.rs` calls
//! [`main`], and tests may parse and run commands through [`Cli`] and [`run`].
//!
//! | command | file |
//! |---|---|
//! | `info` | [`info`] |
//! | `plan` | [`plan`] |
//! | `init-weights`, `init-inputs` | [`init`] |
//! | `check-weights` | [`check_weights`] |
//! | `infer` | [`infer`] (with `--vl`: [`vl`]; `--bundle`: the pipeline) |
//! | `vl` | [`vl`] |
//! | `vae encode`, `vae decode` | [`vae`] |
//! | `bench` | [`bench`] (and [`bench_bundle`] with `--bundle`) |
//! | `bench-vl` | [`bench_vl`] |
//! | `tune` | [`tune`] |
//! | `probe` | [`probe`] |
//! | `serve` | [`serve`] |
//! | `demo` | [`demo`] |
//!
//! [`common`] holds what several commands share.

pub mod bench;
pub mod bench_bundle;
pub mod bench_vl;
pub mod check_weights;
pub mod common;
pub mod demo;
pub mod infer;
pub mod info;
pub mod init;
pub mod plan;
pub mod probe;
pub mod serve;
pub mod tune;
pub mod vae;
pub mod vl;

use clap::{Parser, Subcommand};
use ewam_kernels::Precision;

use crate::context::AdapterChoice;
use crate::Result;

#[derive(Parser, Debug)]
#[command(
    name = "ewam",
    version,
    about = "Portable GPU inference for EWAM world-action robot policies"
)]
pub struct Cli {
    /// Use the adapter whose name contains NAME (case-insensitive).
    #[arg(long, global = true, value_name = "NAME")]
    pub adapter: Option<String>,
    /// Arithmetic of GEMM and attention: f16 on the matrix units
    /// (cooperative matrices; f32 accumulation, weights held as f16) or f32
    /// on the SIMT units. Default: f16 where the adapter has cooperative
    /// matrices, else f32 (see docs/DECISIONS.md, "Precision").
    #[arg(long, global = true, value_name = "f32|f16")]
    pub precision: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// The plan's dispatch list as the engine would build it on an adapter
    /// profile (no GPU, no weights) or this adapter: dispatches per step and
    /// per call, and per GEMM shape class the kernel, its tile, FLOPs and
    /// global-memory bytes (heuristic choices, nothing measured).
    Plan(plan::PlanArgs),
    /// Print the adapter the engine uses, its features and key limits.
    Info(info::InfoArgs),
    /// Write a deterministic random-weights file for a preset.
    InitWeights(init::InitWeightsArgs),
    /// Write a synthetic observation (random VL hidden states, condition
    /// latent and state, seeded noise) for a weights file's model, to try
    /// `infer`, `probe` or `serve` without a robot. Sample b's VL length is
    /// `--vl-tokens` minus b mod 3, its first half image tokens.
    InitInputs(init::InitInputsArgs),
    /// Run one policy call: an inputs file (or, with --bundle, camera
    /// images, an instruction and an optional state file) in, outputs file
    /// out.
    Infer(infer::InferArgs),
    /// Run Qwen3-VL (SPEC section 11): image(s) and an instruction in; writes
    /// `vl.hidden [1, L, N, D]`, `vl.image_mask [1, N]` and `vl.tokens [1, N]`,
    /// the inputs a policy call reads (diff them against transformers).
    Vl(vl::VlArgs),
    /// The Wan2.2 VAE (SPEC section 11): `encode` a camera image into the
    /// normalised condition latent `video.cond_latent [1, z_dim, 1, H/16, W/16]`.
    #[command(subcommand)]
    Vae(vae::VaeCommand),
    /// Scan a weights file for NaN and infinite values, tensor by tensor;
    /// lists every such tensor (count, first index) and exits 1 when any.
    CheckWeights(check_weights::CheckWeightsArgs),
    /// Chunk latency, per-step split, kernel families, FLOPs, memory.
    Bench(bench::BenchArgs),
    /// The Qwen3-VL front end alone: one call's time (min and median of
    /// --reps after a warm-up), FLOPs, launches and memory, for a preset's
    /// random checkpoint (cached like the demo's weights) or a checkpoint.
    BenchVl(bench_vl::BenchVlArgs),
    /// Measure the fastest correct kernel of every GEMM shape a model's plan
    /// uses on this adapter (each candidate self-checked against the CPU
    /// reference first) and print the tuner's table; winners are cached on
    /// disk (`$EWAM_CACHE/tune.json`) and used by later runs.
    Tune(tune::TuneArgs),
    /// Attention-routing analysis of one call (the paper's depth-wise
    /// specialisation): allocation and enrichment per sample, step, block and
    /// source (CSV, JSON), a stage table, step-to-step stability, a routing
    /// heatmap and the handoff curve (PNG); with --intervene, the same call
    /// with keys hidden and a before/after report.
    Probe(probe::ProbeArgs),
    /// Serve the policy over openpi's WebSocket protocol, batching
    /// concurrent clients into one forward pass (until Ctrl-C / SIGTERM).
    Serve(serve::ServeArgs),
    /// The demo, pixels to actions: a random `small` bundle (policy,
    /// Qwen3-VL, Wan2.2 VAE; cached on disk), a synthetic camera image and
    /// an instruction through a 5-step call; prints the action chunk, the
    /// latency split (VAE, Qwen3-VL, once per call, per step) and the
    /// attention allocation of the action queries by stage, and writes the
    /// camera image and the decoded predicted future frames as PNGs.
    Demo(demo::DemoArgs),
}

/// Run the command line of this process; returns its exit code.
pub fn main() -> i32 {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e}");
            1
        }
    }
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    let choice = AdapterChoice {
        name: cli.adapter.clone(),
        precision: cli.precision.as_deref().map(Precision::parse).transpose()?,
        tune: None,
    };
    match cli.command {
        Command::Info(a) => info::run(&choice, &a),
        Command::Plan(a) => plan::run(&choice, &a),
        Command::InitWeights(a) => init::init_weights(&a),
        Command::InitInputs(a) => init::init_inputs(&a),
        Command::Infer(a) => infer::run(&choice, &a),
        Command::Vl(a) => vl::run(&choice, &a),
        Command::Vae(vae::VaeCommand::Encode(a)) => vae::encode(&choice, &a),
        Command::Vae(vae::VaeCommand::Decode(a)) => vae::decode(&choice, &a),
        Command::CheckWeights(a) => check_weights::run(&a),
        Command::Bench(a) => bench::run_command(&choice, a),
        Command::BenchVl(a) => bench_vl::run_command(&choice, &a),
        Command::Tune(a) => tune::run(&choice, &a),
        Command::Probe(a) => probe::run(&choice, &a),
        Command::Serve(a) => serve::run(&choice, &a),
        Command::Demo(a) => demo::run(&choice, &a),
    }
}
