//! The `ewam` command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use ewam_kernels::{Dtype, Gpu};

use crate::call::{CallOptions, Intervention, Outputs};
use crate::context::{AdapterChoice, Context, OPTIONAL_FEATURES};
use crate::flow::{Rtc, RtcMode};
use crate::io::Inputs;
use crate::model::{Config, WeightFile, Weights};
use crate::{Error, Result};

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
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the adapter the engine uses, its features and key limits.
    Info {
        /// Also list every adapter present.
        #[arg(long)]
        all: bool,
    },
    /// Write a deterministic random-weights file for a preset.
    InitWeights {
        /// tiny, small or paper.
        #[arg(long)]
        preset: String,
        #[arg(long)]
        seed: u64,
        /// Storage dtype of every tensor: f32, f16 or bf16.
        #[arg(long, default_value = "f32")]
        dtype: String,
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Run one policy call: inputs file in, outputs file out.
    Infer(InferArgs),
}

/// Arguments of `ewam infer`.
#[derive(clap::Args, Debug, Clone)]
pub struct InferArgs {
    /// Weights file (safetensors with `ewam.config` metadata).
    #[arg(long, value_name = "FILE")]
    pub weights: PathBuf,
    /// Inputs file (SPEC section 6 arrays).
    #[arg(long, value_name = "FILE")]
    pub inputs: PathBuf,
    /// Outputs file; written only when the call succeeds.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Seed of the noise the inputs do not carry.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run the plain CPU reference instead of the GPU.
    #[arg(long)]
    pub cpu: bool,
    /// Also write `attention.allocation [B, steps, layers, 5]`.
    #[arg(long)]
    pub attention_allocation: bool,
    /// Hide sources from action queries in a block range, e.g. `future@10-19`
    /// (sources: vl, vl_text, vl_image, condition, future, video, action;
    /// several joined by commas; repeatable).
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub intervene: Vec<String>,
    /// Real-time chunking against `rtc.prefix`/`rtc.delay`: inpaint or guided.
    #[arg(long, value_name = "MODE")]
    pub rtc: Option<String>,
    /// RTC execution horizon s (required with --rtc).
    #[arg(long, value_name = "S")]
    pub rtc_horizon: Option<usize>,
    /// Guided RTC weight clip beta (default 5).
    #[arg(long, value_name = "B")]
    pub rtc_beta: Option<f64>,
}

impl InferArgs {
    /// The call options these arguments ask of a model with config `cfg`.
    pub fn call_options(&self, cfg: &Config) -> Result<CallOptions> {
        let rtc = match (&self.rtc, self.rtc_horizon, self.rtc_beta) {
            (None, None, None) => None,
            (None, _, _) => {
                return Err(Error::arg(
                    "infer",
                    "--rtc-horizon/--rtc-beta",
                    "given without --rtc inpaint|guided",
                ))
            }
            (Some(mode), horizon, beta) => {
                let mode = RtcMode::parse(mode).map_err(|_| {
                    Error::arg(
                        "infer",
                        "--rtc",
                        format!("`{mode}`: expected inpaint or guided"),
                    )
                })?;
                let horizon = horizon.ok_or_else(|| {
                    Error::arg(
                        "infer",
                        "--rtc-horizon",
                        "required with --rtc (the execution horizon s)",
                    )
                })?;
                if mode == RtcMode::Inpaint && beta.is_some() {
                    return Err(Error::arg(
                        "infer",
                        "--rtc-beta",
                        "applies to --rtc guided only",
                    ));
                }
                Some(Rtc {
                    mode,
                    horizon,
                    beta: beta.unwrap_or(5.0),
                })
            }
        };
        let interventions = self
            .intervene
            .iter()
            .map(|s| Intervention::parse(s, cfg.layers))
            .collect::<Result<Vec<_>>>()?;
        let call = CallOptions {
            steps: self.steps,
            telemetry: self.attention_allocation,
            interventions,
            rtc,
        };
        call.validate(cfg)?;
        Ok(call)
    }
}

/// Run the CLI; returns the process exit code.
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

pub fn run(cli: Cli) -> Result<()> {
    let choice = AdapterChoice {
        name: cli.adapter.clone(),
    };
    match cli.command {
        Command::Info { all } => info(&choice, all),
        Command::InitWeights {
            preset,
            seed,
            dtype,
            out,
        } => init_weights(&preset, seed, &dtype, &out),
        Command::Infer(args) => infer(&choice, &args),
    }
}

fn init_weights(preset: &str, seed: u64, dtype: &str, out: &std::path::Path) -> Result<()> {
    let cfg = Config::preset(preset).map_err(|_| {
        Error::arg(
            "init-weights",
            "--preset",
            format!(
                "`{preset}`: expected one of {}",
                crate::model::config::PRESETS.join(", ")
            ),
        )
    })?;
    let dtype = Dtype::parse_weight(dtype).map_err(|_| {
        Error::arg(
            "init-weights",
            "--dtype",
            format!("`{dtype}`: expected f32, f16 or bf16"),
        )
    })?;
    let bytes = crate::model::init_weights(&cfg, seed, dtype, out, true)?;
    eprintln!(
        "wrote {} ({preset}, seed {seed}, {dtype}, {:.1} MiB of tensors)",
        out.display(),
        bytes as f64 / (1 << 20) as f64
    );
    Ok(())
}

/// `ewam infer`: check everything, run, and only then write `--out`.
fn infer(choice: &AdapterChoice, args: &InferArgs) -> Result<()> {
    let file = WeightFile::open(&args.weights)?;
    let cfg = file.config().clone();
    let call = args.call_options(&cfg)?;
    let inputs = Inputs::read(&args.inputs, &cfg, args.seed)?;
    if call.rtc.is_some() && inputs.rtc.is_none() {
        return Err(Error::arg(
            "infer",
            "--rtc",
            format!("{} has no `rtc.prefix`/`rtc.delay`", args.inputs.display()),
        ));
    }
    let start = std::time::Instant::now();
    let outputs = if args.cpu {
        infer_cpu(&file, &inputs, &call)?
    } else {
        infer_gpu(choice, &file, &inputs, &call)?
    };
    outputs.write(&args.out, &cfg)?;
    eprintln!(
        "wrote {} (batch {}, {} steps, {} in {:.2} s)",
        args.out.display(),
        outputs.batch,
        outputs.steps,
        if args.cpu { "CPU reference" } else { "GPU" },
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One call on the CPU reference (weights dequantised to f32 in memory).
pub fn infer_cpu(file: &WeightFile, inputs: &Inputs, call: &CallOptions) -> Result<Outputs> {
    let weights = Weights::from_file(file)?;
    crate::reference::policy_call(&weights, inputs, call)
}

/// One call on the GPU.
pub fn infer_gpu(
    choice: &AdapterChoice,
    file: &WeightFile,
    inputs: &Inputs,
    call: &CallOptions,
) -> Result<Outputs> {
    let ctx = Context::with_choice(choice)?;
    let engine = crate::graph::Engine::new(ctx, file, true)?;
    engine.run(inputs, call)
}

fn info(choice: &AdapterChoice, all: bool) -> Result<()> {
    if all {
        println!("adapters present (preference order):");
        for a in crate::context::adapters() {
            let i = a.get_info();
            println!(
                "  {} ({}, {:?}, driver {} {})",
                i.name,
                i.backend.to_str(),
                i.device_type,
                i.driver,
                i.driver_info
            );
        }
    }
    let ctx = Context::with_choice(choice)?;
    let i = ctx.adapter_info();
    let l = ctx.limits();
    println!("adapter:      {}", i.name);
    println!("backend:      {}", i.backend.to_str());
    println!(
        "device type:  {:?}{}",
        i.device_type,
        if ctx.is_software() { " (software)" } else { "" }
    );
    println!("driver:       {} {}", i.driver, i.driver_info);
    let used = ctx.features();
    let names: Vec<String> = FEATURE_NAMES
        .iter()
        .filter(|(f, _)| OPTIONAL_FEATURES.contains(*f))
        .map(|(f, n)| format!("{}{}", if used.contains(*f) { "+" } else { "-" }, n))
        .collect();
    println!("features:     {} (+ requested, - absent)", names.join(" "));
    println!(
        "subgroup size: {}..{}",
        i.subgroup_min_size, i.subgroup_max_size
    );
    println!("limits:");
    println!(
        "  max_storage_buffer_binding_size    {} ({} MiB)",
        l.max_storage_buffer_binding_size,
        l.max_storage_buffer_binding_size >> 20
    );
    println!(
        "  max_buffer_size                    {} ({} MiB)",
        l.max_buffer_size,
        l.max_buffer_size >> 20
    );
    println!(
        "  max_storage_buffers_per_shader_stage {}",
        l.max_storage_buffers_per_shader_stage
    );
    println!(
        "  max_compute_workgroup_storage_size {}",
        l.max_compute_workgroup_storage_size
    );
    println!(
        "  max_compute_invocations_per_workgroup {}",
        l.max_compute_invocations_per_workgroup
    );
    println!(
        "  max_compute_workgroups_per_dimension {}",
        l.max_compute_workgroups_per_dimension
    );
    println!(
        "  min_storage_buffer_offset_alignment {}",
        l.min_storage_buffer_offset_alignment
    );
    Ok(())
}

const FEATURE_NAMES: &[(wgpu::Features, &str)] = &[
    (wgpu::Features::SHADER_F16, "shader-f16"),
    (wgpu::Features::SUBGROUP, "subgroups"),
    (wgpu::Features::TIMESTAMP_QUERY, "timestamp-query"),
    (
        wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS,
        "timestamp-query-inside-encoders",
    ),
    (
        wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES,
        "timestamp-query-inside-passes",
    ),
];
