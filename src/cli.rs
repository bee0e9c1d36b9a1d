//! The `ewam` command line.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use ewam_kernels::{Dtype, Gpu, Precision};

use crate::context::{AdapterChoice, Context, OPTIONAL_FEATURES};
use crate::models::ewam::call::{CallOptions, Intervention, Outputs};
use crate::models::ewam::flow::{Rtc, RtcMode};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{Config, WeightFile, Weights};
use crate::tune::TuneMode;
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
    Plan(crate::commands::plan::PlanArgs),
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
        /// The policy's weights file.
        #[arg(long, value_name = "FILE", required_unless_present_any = ["vl_out", "vae_out", "bundle_out"])]
        out: Option<PathBuf>,
        /// Also (or only) write a random Qwen3-VL checkpoint directory whose
        /// width and layers fit the preset's VL stream (with a small
        /// tokenizer), for `ewam vl` / `infer --vl`.
        #[arg(long, value_name = "DIR")]
        vl_out: Option<PathBuf>,
        /// Also (or only) write a random Wan2.2 VAE directory (diffusers
        /// `AutoencoderKLWan`) whose `z_dim` is the preset's latent channels,
        /// for `ewam vae encode`.
        #[arg(long, value_name = "DIR")]
        vae_out: Option<PathBuf>,
        /// Write a random bundle instead (SPEC section 11: ewam.safetensors,
        /// vl/, vae/ in DIR, parts that fit each other), for `infer --bundle`,
        /// `serve --bundle` and the demo.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["out", "vl_out", "vae_out"])]
        bundle_out: Option<PathBuf>,
        /// Replace existing regular files at --out (never a device, FIFO,
        /// socket, directory or symbolic link, nor an input file) and the
        /// checkpoint's files in --vl-out.
        #[arg(long)]
        force: bool,
    },
    /// Write a synthetic observation (random VL hidden states, condition
    /// latent and state, seeded noise) for a weights file's model, to try
    /// `infer`, `probe` or `serve` without a robot. Sample b's VL length is
    /// `--vl-tokens` minus b mod 3, its first half image tokens.
    InitInputs {
        /// The model the observation is for.
        #[arg(long, value_name = "FILE")]
        weights: PathBuf,
        #[arg(long, default_value_t = 1)]
        batch: usize,
        /// VL tokens per sample (the longest sample).
        #[arg(long, default_value_t = 192)]
        vl_tokens: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Replace an existing regular file at --out (never a device, FIFO,
        /// socket, directory or symbolic link, nor an input file).
        #[arg(long)]
        force: bool,
    },
    /// Run one policy call: an inputs file (or, with --bundle, camera
    /// images, an instruction and an optional state file) in, outputs file
    /// out.
    Infer(InferArgs),
    /// Run Qwen3-VL (SPEC section 11): image(s) and an instruction in; writes
    /// `vl.hidden [1, L, N, D]`, `vl.image_mask [1, N]` and `vl.tokens [1, N]`,
    /// the inputs a policy call reads (diff them against transformers).
    Vl(VlArgs),
    /// The Wan2.2 VAE (SPEC section 11): `encode` a camera image into the
    /// normalised condition latent `video.cond_latent [1, z_dim, 1, H/16, W/16]`.
    #[command(subcommand)]
    Vae(VaeCommand),
    /// Scan a weights file for NaN and infinite values, tensor by tensor;
    /// lists every such tensor (count, first index) and exits 1 when any.
    CheckWeights {
        /// Weights file (safetensors with `ewam.config` metadata).
        #[arg(value_name = "FILE")]
        weights: PathBuf,
    },
    /// Chunk latency, per-step split, kernel families, FLOPs, memory.
    Bench(BenchArgs),
    /// The Qwen3-VL front end alone: one call's time (min and median of
    /// --reps after a warm-up), FLOPs, launches and memory, for a preset's
    /// random checkpoint (cached like the demo's weights) or a checkpoint.
    BenchVl(BenchVlArgs),
    /// Measure the fastest correct kernel of every GEMM shape a model's plan
    /// uses on this adapter (each candidate self-checked against the CPU
    /// reference first) and print the tuner's table; winners are cached on
    /// disk (`$EWAM_CACHE/tune.json`) and used by later runs.
    Tune {
        /// small, paper or tiny (random weights, cached like the demo's).
        #[arg(long, default_value = "small", conflicts_with = "weights")]
        preset: String,
        /// Tune for this weights file instead of a preset.
        #[arg(long, value_name = "FILE")]
        weights: Option<PathBuf>,
        /// Batch sizes, comma-separated.
        #[arg(long, default_value = "1", value_delimiter = ',')]
        batch: Vec<usize>,
        /// VL tokens per sample.
        #[arg(long, default_value_t = 192)]
        vl_tokens: usize,
        /// Weight dtype of the preset (default: bf16 for paper, f32 otherwise).
        #[arg(long)]
        dtype: Option<String>,
        /// Five timed runs per candidate instead of two.
        #[arg(long)]
        full: bool,
        /// Where preset weights are cached (as for the demo).
        #[arg(long, value_name = "DIR")]
        cache: Option<PathBuf>,
    },
    /// Attention-routing analysis of one call (the paper's depth-wise
    /// specialisation): allocation and enrichment per sample, step, block and
    /// source (CSV, JSON), a stage table, step-to-step stability, a routing
    /// heatmap and the handoff curve (PNG); with --intervene, the same call
    /// with keys hidden and a before/after report.
    Probe(ProbeArgs),
    /// Serve the policy over openpi's WebSocket protocol, batching
    /// concurrent clients into one forward pass (until Ctrl-C / SIGTERM).
    Serve(ServeArgs),
    /// The demo, pixels to actions: a random `small` bundle (policy,
    /// Qwen3-VL, Wan2.2 VAE; cached on disk), a synthetic camera image and
    /// an instruction through a 5-step call; prints the action chunk, the
    /// latency split (VAE, Qwen3-VL, once per call, per step) and the
    /// attention allocation of the action queries by stage, and writes the
    /// camera image and the decoded predicted future frames as PNGs.
    Demo {
        /// Flow steps.
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// Where the random bundle is cached (default: $EWAM_CACHE,
        /// $XDG_CACHE_HOME/ewam or ~/.cache/ewam).
        #[arg(long, value_name = "DIR")]
        cache: Option<PathBuf>,
        /// Where the PNGs go (default: the cache's `demo/`); the demo's own
        /// earlier pictures there are replaced.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Replace existing files of the PNGs' names that an earlier demo did
        /// not write (in --out, or in the cache's `demo/`).
        #[arg(long)]
        force: bool,
        /// Seed of the weights and of the noise.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// The weights, the observation and the call's length and seed: shared by
/// `infer` and `probe`.
#[derive(clap::Args, Debug, Clone)]
pub struct CallFiles {
    /// Weights file (safetensors with `ewam.config` metadata).
    #[arg(long, value_name = "FILE")]
    pub weights: PathBuf,
    /// Inputs file (SPEC section 6 arrays).
    #[arg(long, value_name = "FILE")]
    pub inputs: PathBuf,
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Seed of the noise the inputs do not carry.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Arguments of `ewam probe`.
#[derive(clap::Args, Debug, Clone)]
pub struct ProbeArgs {
    #[command(flatten)]
    pub call: CallFiles,
    /// Output folder (an existing one, or created in an existing folder).
    #[arg(long, value_name = "DIR", default_value = crate::probe::DEFAULT_OUT)]
    pub out: PathBuf,
    /// Replace (or remove stale) regular files of an earlier probe in --out.
    #[arg(long)]
    pub force: bool,
    /// Extra stages besides the thirds, e.g. `0-9,10-19,20-29` (blocks
    /// 0-based, inclusive).
    #[arg(long, value_name = "RANGES")]
    pub stages: Option<String>,
    /// Also run the call with sources hidden from action queries in a block
    /// range, e.g. `future@10-19` (sources: vl, vl_text, vl_image,
    /// condition, future, video, action; several joined by commas;
    /// repeatable, all united into one intervened call), and report the
    /// change.
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub intervene: Vec<String>,
    /// Write the post-rope K/V of a stream (condition, future, action, vl)
    /// in a block range at every step of the baseline call to
    /// `DIR/kv-SOURCE-FIRST-LAST.safetensors`, e.g. `future@10-19`.
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub capture: Option<String>,
    /// Also run the call with the action queries reading the K/V of a
    /// capture file (from another call of this model) instead of the live
    /// ones, and report the change.
    #[arg(long, value_name = "FILE")]
    pub inject: Option<PathBuf>,
}

/// What `ewam infer` runs: a weights file on an inputs file, or a bundle
/// on camera images, an instruction and an optional state file; and the
/// call's length and seed.
#[derive(clap::Args, Debug, Clone)]
pub struct InferFiles {
    /// Weights file (safetensors with `ewam.config` metadata); required
    /// unless --bundle.
    #[arg(long, value_name = "FILE", required_unless_present = "bundle")]
    pub weights: Option<PathBuf>,
    /// Inputs file (SPEC section 6 arrays); required unless --bundle.
    #[arg(long, value_name = "FILE", required_unless_present = "bundle")]
    pub inputs: Option<PathBuf>,
    /// A bundle directory (SPEC section 11: ewam.safetensors, vl/, vae/):
    /// the first --image, resized to the policy's canvas, through the VAE
    /// encoder into the condition latent; every --image and --prompt
    /// through Qwen3-VL; then the policy, all in one submission.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "inputs", "vl"])]
    pub bundle: Option<PathBuf>,
    /// With --bundle: an arrays file with `action.state [1, state_dim]` and
    /// optionally `video.noise`, `action.noise`, `rtc.prefix`/`rtc.delay`
    /// (never `vl.*` or `video.cond_latent`: the bundle computes them).
    /// Default: zero state, noise from --seed.
    #[arg(long, value_name = "FILE", requires = "bundle")]
    pub state: Option<PathBuf>,
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Seed of the noise the inputs do not carry.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl InferFiles {
    /// `--weights` and `--inputs` (clap requires them without --bundle).
    pub fn files(&self) -> Result<(&std::path::Path, &std::path::Path)> {
        fn need<'a>(v: &'a Option<PathBuf>, flag: &str, what: &str) -> Result<&'a std::path::Path> {
            v.as_deref().ok_or_else(|| {
                Error::arg("infer", flag, format!("required unless --bundle: {what}"))
            })
        }
        Ok((
            need(&self.weights, "--weights", "the weights file")?,
            need(&self.inputs, "--inputs", "the inputs file")?,
        ))
    }
}

/// Arguments of `ewam infer`.
#[derive(clap::Args, Debug, Clone)]
pub struct InferArgs {
    #[command(flatten)]
    pub call: InferFiles,
    /// Compute the VL hidden states in the engine (Qwen3-VL), in the same
    /// submission as the policy call; the inputs file then holds no `vl.*`
    /// (--vl), or the bundle's Qwen3-VL reads --image and --prompt.
    #[command(flatten)]
    pub front: VlFiles,
    /// Outputs file; written only when the call succeeds.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out (never a device, FIFO,
    /// socket, directory or symbolic link, nor an input file), and existing
    /// frames in --future-png.
    #[arg(long)]
    pub force: bool,
    /// With --bundle: also decode the predicted future latent with the
    /// bundle's VAE decoder and write its frames as `frame_NNN.png` into DIR
    /// (created if missing).
    #[arg(long, value_name = "DIR")]
    pub future_png: Option<PathBuf>,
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
    /// Scan the weights for NaN/Inf at load (as `ewam check-weights`).
    #[arg(long)]
    pub check_weights: bool,
    /// Also check the residual streams after every block of every step, so
    /// that a non-finite result names the first (step, block, stream) that
    /// went non-finite (also `EWAM_CHECK_ACTIVATIONS=1`; GPU only).
    #[arg(long)]
    pub check_activations: bool,
}

/// The front end of a call: a Qwen3-VL checkpoint, images and an instruction.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct VlFiles {
    /// Qwen3-VL checkpoint directory (config.json, model.safetensors or
    /// shards, tokenizer.json, preprocessor_config.json).
    #[arg(long, value_name = "DIR")]
    pub vl: Option<PathBuf>,
    /// Camera image (PNG or JPEG), in prompt order; repeatable (with
    /// `infer --bundle`, the first is also the VAE's condition frame).
    #[arg(long, value_name = "FILE")]
    pub image: Vec<PathBuf>,
    /// The instruction.
    #[arg(long, value_name = "TEXT")]
    pub prompt: Option<String>,
}

/// Arguments of `ewam vl`.
#[derive(clap::Args, Debug, Clone)]
pub struct VlArgs {
    #[command(flatten)]
    pub front: VlFiles,
    /// Outputs file (safetensors); written only when the call succeeds.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out.
    #[arg(long)]
    pub force: bool,
    /// Run the plain CPU reference instead of the GPU.
    #[arg(long)]
    pub cpu: bool,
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

/// `ewam vae ...`.
#[derive(Subcommand, Debug, Clone)]
pub enum VaeCommand {
    /// Encode one image (resized to the canvas when its size differs) as one
    /// causal first frame; writes `video.cond_latent`.
    Encode(VaeEncodeArgs),
    /// Decode a latent (`video.future_latent`, else `video.cond_latent`, of
    /// one sample) to frames: writes `frame_000.png`, ... into --out.
    Decode(VaeDecodeArgs),
}

/// Arguments of `ewam vae decode`.
#[derive(clap::Args, Debug, Clone)]
pub struct VaeDecodeArgs {
    /// A diffusers `AutoencoderKLWan` directory (config.json,
    /// diffusion_pytorch_model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub vae: PathBuf,
    /// A safetensors arrays file holding a normalised latent `[B, z, T, h,
    /// w]` (f32): an `ewam infer` output or an `ewam vae encode` one.
    #[arg(long, value_name = "FILE")]
    pub latent: PathBuf,
    /// Which array to decode; default `video.future_latent` if present,
    /// else `video.cond_latent`.
    #[arg(long, value_name = "NAME")]
    pub key: Option<String>,
    /// Which sample of the batch to decode.
    #[arg(long, default_value_t = 0)]
    pub sample: usize,
    /// Directory for the frames (created if missing; its parent must exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Also write the frames unquantised: f32 `video.frames [1, 3, F, H,
    /// W]` in [-1, 1] (safetensors).
    #[arg(long, value_name = "FILE")]
    pub arrays: Option<PathBuf>,
    /// Replace existing regular files `frame_NNN.png` in --out (and --arrays).
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `ewam vae encode`.
#[derive(clap::Args, Debug, Clone)]
pub struct VaeEncodeArgs {
    /// A diffusers `AutoencoderKLWan` directory (config.json,
    /// diffusion_pytorch_model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub vae: PathBuf,
    /// Camera image (PNG or JPEG).
    #[arg(long, value_name = "FILE")]
    pub image: PathBuf,
    /// Canvas height and width (multiples of 16); default: the canvas of
    /// --weights, else the image's own size.
    #[arg(long, requires = "width", conflicts_with = "weights")]
    pub height: Option<usize>,
    #[arg(long, requires = "height", conflicts_with = "weights")]
    pub width: Option<usize>,
    /// A policy whose canvas (16 x latent_height, 16 x latent_width) and
    /// latent channels the latent is for.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Outputs file (safetensors).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out.
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `ewam serve`.
#[derive(clap::Args, Debug, Clone)]
pub struct ServeArgs {
    /// Weights file (safetensors with `ewam.config` metadata).
    #[arg(long, value_name = "FILE", required_unless_present = "bundle")]
    pub weights: Option<PathBuf>,
    /// A bundle directory (SPEC section 11: ewam.safetensors, vl/, vae/):
    /// the policy, Qwen3-VL and the Wan2.2 VAE encoder; pixel observations
    /// (`observation/image`, `prompt`, `observation/state`) need no
    /// precomputed `video/cond_latent`: the VAE encodes the camera image,
    /// resized to the bundle's canvas, on the device.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "vl", "preset", "dtype", "cache"])]
    pub bundle: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port to listen on (0: any free port, printed at start-up).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Flow steps of every call.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Most observations run as one batch (plans for 1..=B are built at start-up).
    #[arg(long, default_value_t = 8, value_name = "B")]
    pub max_batch: usize,
    /// How long the first request of a batch waits for others (0: take only
    /// what is already queued).
    #[arg(long, default_value_t = 2.0, value_name = "MS")]
    pub batch_window_ms: f64,
    /// VL rows every observation is padded to; longer VL sequences are rejected.
    #[arg(long, default_value_t = crate::serve::DEFAULT_VL_TOKENS, value_name = "N")]
    pub vl_tokens: usize,
    /// Most text-context rows of an observation (cross-attention models).
    #[arg(long, default_value_t = crate::serve::DEFAULT_MAX_TEXT_LEN, value_name = "L")]
    pub max_text_len: usize,
    /// Largest message accepted (default: the largest valid observation plus 64 KiB).
    #[arg(long, value_name = "BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Real-time chunking for observations with `rtc/prefix` and `rtc/delay`: inpaint or guided.
    #[arg(long, value_name = "MODE")]
    pub rtc: Option<String>,
    /// RTC execution horizon s (required with --rtc).
    #[arg(long, value_name = "S")]
    pub rtc_horizon: Option<usize>,
    /// Guided RTC weight clip beta (default 5).
    #[arg(long, value_name = "B")]
    pub rtc_beta: Option<f64>,
    /// Close a connection whose message (or request head) stalls this long
    /// without a byte (close code 1008).
    #[arg(long, default_value_t = 30.0, value_name = "S")]
    pub read_timeout_s: f64,
    /// Close a connection without any frame (requests, pings) this long
    /// (close code 1000).
    #[arg(long, default_value_t = 300.0, value_name = "S")]
    pub idle_timeout_s: f64,
    /// Most WebSocket connections at once; an upgrade over the cap gets HTTP 503.
    #[arg(long, default_value_t = crate::serve::DEFAULT_MAX_CONNECTIONS, value_name = "N")]
    pub max_connections: usize,
    /// Print a line for every connection opened and closed.
    #[arg(long)]
    pub verbose: bool,
    /// Scan the weights for NaN/Inf at load (as `ewam check-weights`).
    #[arg(long)]
    pub check_weights: bool,
    /// Qwen3-VL checkpoint directory: also accept observations with
    /// `observation/image` (uint8 [H, W, 3]), optional
    /// `observation/wrist_image` and `prompt` instead of `vl/hidden`.
    #[arg(long, value_name = "DIR")]
    pub vl: Option<PathBuf>,
    /// Most cached VL results of repeated prompt + image(s) (0: no cache).
    #[arg(long, default_value_t = crate::serve::front::DEFAULT_VL_CACHE, value_name = "N")]
    pub vl_cache: usize,
}

impl InferArgs {
    /// The call options these arguments ask of a model with config `cfg`.
    pub fn call_options(&self, cfg: &Config) -> Result<CallOptions> {
        let rtc = rtc_options(
            "infer",
            self.rtc.as_deref(),
            self.rtc_horizon,
            self.rtc_beta,
        )?;
        let interventions = self
            .intervene
            .iter()
            .map(|s| Intervention::parse(s, cfg.layers))
            .collect::<Result<Vec<_>>>()?;
        let call = CallOptions {
            steps: self.call.steps,
            telemetry: self.attention_allocation,
            interventions,
            rtc,
            ..Default::default()
        };
        call.validate(cfg)?;
        Ok(call)
    }
}

/// The RTC options of `--rtc MODE --rtc-horizon S [--rtc-beta B]` (`command`
/// names the subcommand in errors).
pub fn rtc_options(
    command: &str,
    mode: Option<&str>,
    horizon: Option<usize>,
    beta: Option<f64>,
) -> Result<Option<Rtc>> {
    Ok(match (mode, horizon, beta) {
        (None, None, None) => None,
        (None, _, _) => {
            return Err(Error::arg(
                command,
                "--rtc-horizon/--rtc-beta",
                "given without --rtc inpaint|guided",
            ))
        }
        (Some(mode), horizon, beta) => {
            let mode = RtcMode::parse(mode).map_err(|_| {
                Error::arg(
                    command,
                    "--rtc",
                    format!("`{mode}`: expected inpaint or guided"),
                )
            })?;
            let horizon = horizon.ok_or_else(|| {
                Error::arg(
                    command,
                    "--rtc-horizon",
                    "required with --rtc (the execution horizon s)",
                )
            })?;
            if mode == RtcMode::Inpaint && beta.is_some() {
                return Err(Error::arg(
                    command,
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
    })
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

/// The weights file of a preset (random, cached in `cache`) or `weights`.
/// A preset's weight dtype: `--dtype`, else bf16 for `paper`, f32 otherwise.
fn preset_dtype(cmd: &str, preset: &str, dtype: Option<&str>) -> Result<Dtype> {
    match dtype {
        Some(d) => Dtype::parse_weight(d)
            .map_err(|_| Error::arg(cmd, "--dtype", format!("`{d}`: expected f32, f16 or bf16"))),
        None if preset == "paper" => Ok(Dtype::BF16),
        None => Ok(Dtype::F32),
    }
}

/// `ewam bench-vl`.
fn bench_vl(choice: &AdapterChoice, a: &BenchVlArgs) -> Result<()> {
    if let Some(j) = &a.json {
        check_out("bench-vl", "--json", j, a.force, &[])?;
    }
    let dir = match &a.vl {
        Some(d) => d.clone(),
        None => {
            let dtype = preset_dtype("bench-vl", &a.preset, a.dtype.as_deref())?;
            crate::bench_vl::cached_checkpoint(&cache_dir(a.cache.clone()), &a.preset, 0, dtype)?
        }
    };
    let ctx = open(choice)?;
    let b = crate::bench_vl::run(&ctx, &dir, [a.height, a.width], a.reps)?;
    print!("{}", crate::bench_vl::render(&b));
    if let Some(j) = &a.json {
        let text = serde_json::to_string_pretty(&b).map_err(|e| Error::Internal(e.to_string()))?;
        crate::files::stfile::write_atomic(j, text.as_bytes())?;
    }
    Ok(())
}

fn preset_weights(
    cmd: &str,
    preset: &str,
    weights: Option<PathBuf>,
    dtype: Option<String>,
    cache: Option<PathBuf>,
) -> Result<PathBuf> {
    let dtype = preset_dtype(cmd, preset, dtype.as_deref())?;
    match weights {
        Some(w) => Ok(w),
        None => {
            if !["small", "paper", "tiny"].contains(&preset) {
                return Err(Error::arg(
                    cmd,
                    "--preset",
                    format!("`{preset}`: expected small, paper or tiny"),
                ));
            }
            cached_weights(&cache_dir(cache), preset, 0, dtype)
        }
    }
}

/// `ewam tune`: build the plans of `batches` (each GEMM launch measures its
/// shape class on first use), then print the tuner's table.
fn tune(
    choice: &AdapterChoice,
    weights: &std::path::Path,
    batches: &[usize],
    vl_tokens: usize,
) -> Result<()> {
    if batches.contains(&0) || vl_tokens == 0 {
        return Err(Error::arg(
            "tune",
            "--batch/--vl-tokens",
            "every value must be >= 1",
        ));
    }
    let file = WeightFile::open(weights)?;
    let text_len = if file.config().video.cross_attn {
        16
    } else {
        0
    };
    check_sizes(file.config(), "tune", batches, vl_tokens, text_len, &[1])?;
    let ctx = open(choice)?;
    println!(
        "adapter: {} (precision {})",
        ctx.describe(),
        ctx.precision()
    );
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    for &batch in batches {
        let shape = crate::PlanShape {
            batch,
            vl_tokens,
            text_len: if engine.config().video.cross_attn {
                16
            } else {
                0
            },
            max_steps: crate::DEFAULT_MAX_STEPS,
        };
        engine.build_plan(shape, Default::default())?;
    }
    let tuner = engine
        .ctx
        .tuner()
        .ok_or_else(|| Error::Internal("the context has no tuner".into()))?;
    print!("{}", tuner.report());
    println!(
        "{} shape classes measured now, {} in the cache",
        tuner.measured().len(),
        tuner.entries().len()
    );
    Ok(())
}

/// Check a command's call-shape flags (`--batch`, `--vl-tokens`, `--steps`,
/// each list at its largest) against [`crate::models::ewam::bounds`] before any
/// weights are uploaded or buffers allocated.
fn check_sizes(
    cfg: &Config,
    command: &str,
    batches: &[usize],
    vl_tokens: usize,
    text_len: usize,
    steps: &[usize],
) -> Result<()> {
    let most = |v: &[usize]| v.iter().copied().max().unwrap_or(1);
    let shape = crate::models::ewam::bounds::Shape {
        batch: ("--batch", most(batches)),
        vl_tokens: ("--vl-tokens", vl_tokens),
        text_len: ("text rows", text_len),
        steps: ("--steps", most(steps).max(crate::DEFAULT_MAX_STEPS)),
    };
    crate::models::ewam::bounds::check_shape(cfg, command, &shape)
}

/// The context of a command: the chosen adapter, with the precision asked
/// for or, when none was, f16 where the adapter has the matrix units.
pub fn open(choice: &AdapterChoice) -> Result<Context> {
    let ctx = Context::with_choice(choice)?;
    match choice.precision {
        Some(_) => Ok(ctx),
        None => {
            let p = ctx.default_precision();
            ctx.with_precision(p)
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    let choice = AdapterChoice {
        name: cli.adapter.clone(),
        precision: cli.precision.as_deref().map(Precision::parse).transpose()?,
        tune: None,
    };
    match cli.command {
        Command::Info { all } => info(&choice, all),
        Command::Plan(a) => crate::commands::plan::run(&choice, &a),
        Command::InitWeights {
            preset,
            seed,
            dtype,
            bundle_out: Some(dir),
            force,
            ..
        } => init_bundle(&preset, seed, &dtype, &dir, force),
        Command::InitWeights {
            preset,
            seed,
            dtype,
            out,
            vl_out,
            vae_out,
            bundle_out: None,
            force,
        } => init_weights(
            &preset,
            seed,
            &dtype,
            InitOuts {
                policy: out.as_deref(),
                vl: vl_out.as_deref(),
                vae: vae_out.as_deref(),
            },
            force,
        ),
        Command::InitInputs {
            weights,
            batch,
            vl_tokens,
            seed,
            out,
            force,
        } => init_inputs(&weights, batch, vl_tokens, seed, &out, force),
        Command::Infer(args) => infer(&choice, &args),
        Command::Vl(args) => crate::frontend::vl_command(&choice, &args),
        Command::Vae(VaeCommand::Encode(args)) => crate::frontend::vae_encode(&choice, &args),
        Command::Vae(VaeCommand::Decode(args)) => crate::frontend::vae_decode(&choice, &args),
        Command::BenchVl(args) => bench_vl(&choice, &args),
        Command::CheckWeights { weights } => check_weights(&weights),
        Command::Probe(args) => probe(&choice, &args),
        Command::Serve(args) => serve(&choice, &args),
        Command::Demo {
            steps,
            cache,
            out,
            force,
            seed,
        } => crate::demo::run(
            &choice,
            &crate::demo::DemoArgs {
                steps,
                cache: cache_dir(cache),
                seed,
                out,
                force,
            },
        ),
        Command::Tune {
            preset,
            weights,
            batch,
            vl_tokens,
            dtype,
            full,
            cache,
        } => {
            let path = preset_weights("tune", &preset, weights, dtype, cache)?;
            let mode = if full {
                TuneMode::Full
            } else {
                TuneMode::Quick
            };
            tune(
                &AdapterChoice {
                    tune: Some(mode),
                    ..choice
                },
                &path,
                &batch,
                vl_tokens,
            )
        }
        Command::Bench(a) => bench(&choice, a),
    }
}

/// `ewam bench` (with `--bundle`, the front end's parts after the policy's report).
fn bench(choice: &AdapterChoice, a: BenchArgs) -> Result<()> {
    let BenchArgs {
        preset,
        weights,
        steps,
        batch,
        dtype,
        reps,
        vl_tokens,
        recompute,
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
        Some(d) => Some(crate::pipeline::BundleEngine::open(open(choice)?, d, true)?),
        None => None,
    };
    let path = match &bundle {
        Some(d) => d.join(crate::bundle::POLICY_FILE),
        None => preset_weights("bench", &preset, weights, dtype, cache.clone())?,
    };
    let file = WeightFile::open(&path)?;
    if check_weights {
        crate::models::ewam::finite::check(&file)?;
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
    let own;
    let engine = match &be {
        Some(be) => &be.engine,
        None => {
            own = crate::models::ewam::Engine::new(open(choice)?, &file, true)?;
            &own
        }
    };
    let opts = crate::bench::BenchOptions {
        steps,
        batches: batch,
        reps,
        vl_tokens,
        recompute,
        progress: true,
    };
    let first_steps = opts.steps[0];
    let mut report = crate::bench::run(engine, &opts)?;
    report.weights_dtype = wdtype.name().to_string();
    print!("{}", crate::bench::render(&report));
    if vl {
        let dir = crate::bench_vl::cached_checkpoint(&cache_dir(cache), &preset, 0, wdtype)?;
        let b = crate::bench_vl::run(&engine.ctx, &dir, [320, 384], reps)?;
        print!("\n{}", crate::bench_vl::render(&b));
    }
    let front = match &be {
        Some(be) => {
            let b = crate::bench_bundle::run(be, first_steps, reps)?;
            print!("\n{}", crate::bench_bundle::render(&b));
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

/// Check that a writing command may write the file `out` (given by `flag`)
/// before it computes anything: [`crate::files::outfile::check`].
fn check_out(
    command: &str,
    flag: &str,
    out: &std::path::Path,
    force: bool,
    inputs: &[(&str, &std::path::Path)],
) -> Result<()> {
    crate::files::outfile::check(&crate::files::outfile::Output {
        command,
        flag,
        target: crate::files::outfile::Target::File(out),
        force,
        inputs,
    })
}

/// `ewam init-inputs`.
fn init_inputs(
    weights: &std::path::Path,
    batch: usize,
    vl_tokens: usize,
    seed: u64,
    out: &std::path::Path,
    force: bool,
) -> Result<()> {
    check_out(
        "init-inputs",
        "--out",
        out,
        force,
        &[("--weights", weights)],
    )?;
    let cfg = WeightFile::open(weights)?.config().clone();
    if batch == 0 || vl_tokens == 0 {
        return Err(Error::arg(
            "init-inputs",
            "--batch/--vl-tokens",
            "must be >= 1",
        ));
    }
    Inputs::try_synthetic(&cfg, "init-inputs", batch, vl_tokens, seed)?.write(out, &cfg)?;
    eprintln!(
        "wrote {} (batch {batch}, {vl_tokens} VL tokens, seed {seed})",
        out.display()
    );
    Ok(())
}

/// What `ewam init-weights` writes.
struct InitOuts<'a> {
    policy: Option<&'a std::path::Path>,
    vl: Option<&'a std::path::Path>,
    vae: Option<&'a std::path::Path>,
}

/// Check that `init-weights` may write the files `names` in `dir` (`flag`).
fn check_dir_out(flag: &str, dir: &std::path::Path, names: &[&str], force: bool) -> Result<()> {
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    crate::files::outfile::check(&crate::files::outfile::Output {
        command: "init-weights",
        flag,
        target: crate::files::outfile::Target::Dir(dir, &names),
        force,
        inputs: &[],
    })
}

/// `init-weights --bundle-out DIR`.
/// `init-weights --dtype`.
fn init_dtype(dtype: &str) -> Result<Dtype> {
    Dtype::parse_weight(dtype).map_err(|_| {
        Error::arg(
            "init-weights",
            "--dtype",
            format!("`{dtype}`: expected f32, f16 or bf16"),
        )
    })
}

fn init_bundle(
    preset: &str,
    seed: u64,
    dtype: &str,
    dir: &std::path::Path,
    force: bool,
) -> Result<()> {
    let dtype = init_dtype(dtype)?;
    if !crate::models::ewam::config::PRESETS.contains(&preset) {
        return Err(Error::arg(
            "init-weights",
            "--preset",
            format!(
                "`{preset}`: expected one of {}",
                crate::models::ewam::config::PRESETS.join(", ")
            ),
        ));
    }
    let names = crate::bundle::files();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    check_dir_out("--bundle-out", dir, &names, force)?;
    let [p, v, a] = crate::bundle::write_random(preset, seed, dtype, dir)?;
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    eprintln!(
        "wrote bundle {} (`{preset}`, seed {seed}, {dtype}: policy {:.1} MiB, Qwen3-VL {:.1} MiB, \
         Wan2.2 VAE {:.1} MiB of tensors)",
        dir.display(),
        mib(p),
        mib(v),
        mib(a)
    );
    Ok(())
}

fn init_weights(
    preset: &str,
    seed: u64,
    dtype: &str,
    outs: InitOuts<'_>,
    force: bool,
) -> Result<()> {
    let (out, vl_out) = (outs.policy, outs.vl);
    let cfg = Config::preset(preset).map_err(|_| {
        Error::arg(
            "init-weights",
            "--preset",
            format!(
                "`{preset}`: expected one of {}",
                crate::models::ewam::config::PRESETS.join(", ")
            ),
        )
    })?;
    let dtype = init_dtype(dtype)?;
    if let Some(out) = out {
        check_out("init-weights", "--out", out, force, &[])?;
    }
    let vl_cfg = crate::models::qwen3vl::config::Qwen3VlConfig::preset(preset)?;
    if let Some(dir) = vl_out {
        crate::frontend::check_vl_fits(&cfg, &vl_cfg, dir)?;
        check_dir_out("--vl-out", dir, &crate::models::qwen3vl::init::FILES, force)?;
    }
    let vae_cfg = crate::models::wan_vae::config::WanVaeConfig::preset(preset)?;
    if let Some(dir) = outs.vae {
        crate::frontend::check_vae_fits(&cfg, &vae_cfg, dir)?;
        check_dir_out(
            "--vae-out",
            dir,
            &crate::models::wan_vae::init::FILES,
            force,
        )?;
    }
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    if let Some(out) = out {
        let bytes = crate::models::ewam::init_weights(&cfg, seed, dtype, out, true)?;
        eprintln!(
            "wrote {} ({preset}, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            out.display(),
            mib(bytes)
        );
    }
    if let Some(dir) = vl_out {
        let bytes =
            crate::models::qwen3vl::init::write_checkpoint(&vl_cfg, seed, dtype, dir, true)?;
        eprintln!(
            "wrote {} (Qwen3-VL `{preset}`, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            dir.display(),
            mib(bytes)
        );
    }
    if let Some(dir) = outs.vae {
        let bytes = crate::models::wan_vae::init::write_vae(&vae_cfg, seed, dtype, dir, true)?;
        eprintln!(
            "wrote {} (Wan2.2 VAE `{preset}`, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            dir.display(),
            mib(bytes)
        );
    }
    Ok(())
}

/// `ewam infer`: check everything, run, and only then write `--out`.
fn infer(choice: &AdapterChoice, args: &InferArgs) -> Result<()> {
    if let Some(dir) = &args.call.bundle {
        return crate::frontend::infer_bundle(choice, args, dir);
    }
    if args.call.state.is_some() {
        // clap's `requires` does not fire while --weights (which conflicts
        // with --bundle) is given.
        return Err(Error::arg(
            "infer",
            "--state",
            "only with --bundle (without it, the state is in the --inputs file)",
        ));
    }
    if args.future_png.is_some() {
        return Err(Error::arg(
            "infer",
            "--future-png",
            "only with --bundle (its VAE decodes the predicted future; without a bundle, \
             run `ewam vae decode` on the outputs file)",
        ));
    }
    let (weights, inputs_path) = args.call.files()?;
    check_out(
        "infer",
        "--out",
        &args.out,
        args.force,
        &[("--weights", weights), ("--inputs", inputs_path)],
    )?;
    let file = WeightFile::open(weights)?;
    if args.check_weights {
        crate::models::ewam::finite::check(&file)?;
    }
    let cfg = file.config().clone();
    let call = args.call_options(&cfg)?;
    if args.front.vl.is_some() {
        let o = crate::PlanOptions {
            check_activations: args.check_activations,
            ..Default::default()
        };
        return crate::frontend::infer_with_vl(choice, args, &file, &call, o);
    }
    crate::frontend::no_front_flags("infer", &args.front)?;
    let inputs = Inputs::read(inputs_path, &cfg, args.call.seed)?;
    if call.rtc.is_some() && inputs.rtc.is_none() {
        return Err(Error::arg(
            "infer",
            "--rtc",
            format!("{} has no `rtc.prefix`/`rtc.delay`", inputs_path.display()),
        ));
    }
    let start = std::time::Instant::now();
    let outputs = if args.cpu {
        infer_cpu(&file, &inputs, &call)?
    } else {
        let options = crate::PlanOptions {
            check_activations: args.check_activations,
            ..Default::default()
        };
        infer_gpu(choice, &file, &inputs, &call, options)?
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

/// `ewam probe`: check every argument, run, render, and only then write
/// `--out`.
fn probe(choice: &AdapterChoice, args: &ProbeArgs) -> Result<()> {
    use crate::probe::{self, ProbeSpec, Provenance};
    let file = WeightFile::open(&args.call.weights)?;
    let cfg = file.config().clone();
    let capture = args
        .capture
        .as_deref()
        .map(|c| crate::models::ewam::call::KvCapture::parse(c, cfg.layers, "--capture"))
        .transpose()?;
    let inject = match &args.inject {
        Some(p) => Some((
            p.display().to_string(),
            std::sync::Arc::new(crate::models::ewam::call::KvData::read(p, &cfg)?),
        )),
        None => None,
    };
    let spec = ProbeSpec::new(
        &cfg,
        args.call.steps,
        args.stages.as_deref(),
        &args.intervene,
    )?
    .with_kv(&cfg, capture, inject)?;
    let names = spec.file_names();
    let mut inputs: Vec<(&str, &std::path::Path)> = vec![
        ("--weights", &args.call.weights),
        ("--inputs", &args.call.inputs),
    ];
    inputs.extend(args.inject.iter().map(|p| ("--inject", p.as_path())));
    crate::files::outfile::check(&crate::files::outfile::Output {
        command: "probe",
        flag: "--out",
        target: crate::files::outfile::Target::Dir(&args.out, &names),
        force: args.force,
        inputs: &inputs,
    })?;
    let inputs = Inputs::read(&args.call.inputs, &cfg, args.call.seed)?;
    let ctx = open(choice)?;
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    let provenance = Provenance {
        weights: args.call.weights.display().to_string(),
        inputs: args.call.inputs.display().to_string(),
        seed: args.call.seed,
    };
    let result = probe::run(&engine, &inputs, spec, provenance)?;
    print!("{}", result.report());
    let written = result.write(&args.out)?;
    println!(
        "
wrote {} files to {}:",
        written.len(),
        args.out.display()
    );
    for p in &written {
        if let Some(n) = p.file_name() {
            println!("  {}", n.to_string_lossy());
        }
    }
    Ok(())
}

/// `ewam serve`: load once, build plans, serve until interrupted.
fn serve(choice: &AdapterChoice, args: &ServeArgs) -> Result<()> {
    let (file, vl, vae) = match (&args.bundle, &args.weights) {
        (Some(dir), _) => {
            let b = crate::bundle::Bundle::open(dir)?;
            (b.policy, Some(b.vl_dir), Some(b.vae_dir))
        }
        (None, Some(w)) => (WeightFile::open(w)?, args.vl.clone(), None),
        (None, None) => {
            return Err(Error::arg(
                "serve",
                "--weights",
                "required (or --bundle DIR)",
            ))
        }
    };
    if args.check_weights {
        crate::models::ewam::finite::check(&file)?;
    }
    let cfg = file.config().clone();
    let shape = crate::models::ewam::bounds::Shape {
        batch: ("--max-batch", args.max_batch),
        vl_tokens: ("--vl-tokens", args.vl_tokens),
        text_len: ("--max-text-len", args.max_text_len),
        steps: ("--steps", args.steps.max(crate::DEFAULT_MAX_STEPS)),
    };
    crate::models::ewam::bounds::check_shape(&cfg, "serve", &shape)?;
    let rtc = rtc_options(
        "serve",
        args.rtc.as_deref(),
        args.rtc_horizon,
        args.rtc_beta,
    )?;
    if let Some(r) = &rtc {
        r.validate(cfg.action.chunk)?;
    }
    if !(args.batch_window_ms.is_finite() && args.batch_window_ms >= 0.0) {
        return Err(Error::arg(
            "serve",
            "--batch-window-ms",
            format!("{} must be finite and >= 0", args.batch_window_ms),
        ));
    }
    let opts = crate::serve::ServeOptions {
        host: args.host.clone(),
        port: args.port,
        steps: args.steps,
        max_batch: args.max_batch,
        batch_window: std::time::Duration::from_secs_f64(args.batch_window_ms / 1e3),
        vl_tokens: args.vl_tokens,
        max_text_len: args.max_text_len,
        max_message_bytes: args.max_message_bytes,
        rtc,
        read_timeout: crate::serve::timeout_seconds("--read-timeout-s", args.read_timeout_s)?,
        idle_timeout: crate::serve::timeout_seconds("--idle-timeout-s", args.idle_timeout_s)?,
        max_connections: args.max_connections,
        verbose: args.verbose,
        vl,
        vl_cache: args.vl_cache,
        vl_cache_bytes: crate::serve::front::DEFAULT_VL_CACHE_BYTES,
        vae,
    };
    // Bind first: a bad address or one in use fails before the model loads.
    let mut server = crate::serve::Server::bind(&opts, true)?;
    eprintln!(
        "ewam serve: bound to {}; loading the model and warming up (GET /healthz answers 503 until ready)",
        server.local_addr()
    );
    let ctx = open(choice)?;
    let adapter = ctx.describe();
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    server.serve(engine)?;
    eprintln!(
        "ewam serve: listening on ws://{} ({adapter}; {} steps, batches of 1..={} within {} ms, VL padded to {} tokens{}, messages up to {} bytes, at most {} connections); GET /healthz answers 200",
        server.local_addr(),
        opts.steps,
        opts.max_batch,
        args.batch_window_ms,
        opts.vl_tokens,
        match (&opts.vl, &opts.vae) {
            (Some(_), None) => format!(", pixels through Qwen3-VL, VL cache {}", opts.vl_cache),
            (Some(_), Some(_)) => format!(
                ", pixels through Qwen3-VL and the Wan2.2 VAE (bundle), front-end cache {}",
                opts.vl_cache
            ),
            _ => String::new(),
        },
        opts.message_limit(&cfg),
        opts.max_connections,
    );
    let summary = server.wait();
    eprintln!("ewam serve: stopped: {summary}");
    Ok(())
}

/// The cache directory of the demo's weights.
pub fn cache_dir(explicit: Option<PathBuf>) -> PathBuf {
    if let Some(d) = explicit {
        return d;
    }
    if let Some(d) = std::env::var_os("EWAM_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("ewam");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("ewam"),
        None => std::env::temp_dir().join("ewam-cache"),
    }
}

/// Random weights of a preset in the cache, written on first use.
pub fn cached_weights(
    dir: &std::path::Path,
    preset: &str,
    seed: u64,
    dtype: Dtype,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let path = dir.join(format!("{preset}-seed{seed}-{dtype}.safetensors"));
    // Opened only when a regular file (a FIFO would block the open); one
    // that does not load is rewritten, but never a link, device or anything
    // else that is not a regular file.
    if std::fs::metadata(&path).is_ok_and(|m| m.is_file()) && WeightFile::open(&path).is_ok() {
        return Ok(path);
    }
    check_out("weights cache", "--cache", &path, true, &[])?;
    let cfg = Config::preset(preset)?;
    eprintln!(
        "demo: writing random `{preset}` weights to {} (once)",
        path.display()
    );
    crate::models::ewam::init_weights(&cfg, seed, dtype, &path, true)?;
    Ok(path)
}

/// One call on the CPU reference (weights dequantised to f32 in memory).
pub fn infer_cpu(file: &WeightFile, inputs: &Inputs, call: &CallOptions) -> Result<Outputs> {
    let weights = Weights::from_file(file)?;
    crate::models::ewam::reference::policy_call(&weights, inputs, call)
}

/// One call on the GPU.
pub fn infer_gpu(
    choice: &AdapterChoice,
    file: &WeightFile,
    inputs: &Inputs,
    call: &CallOptions,
    options: crate::PlanOptions,
) -> Result<Outputs> {
    let ctx = open(choice)?;
    let engine = crate::models::ewam::Engine::new(ctx, file, true)?;
    engine.run_with(inputs, call, options).map(|(o, _)| o)
}

/// `ewam check-weights`: every tensor holding NaN/Inf on stdout, rc 1 when any.
fn check_weights(path: &std::path::Path) -> Result<()> {
    let file = WeightFile::open(path)?;
    let bad = crate::models::ewam::finite::scan(&file)?;
    for t in &bad {
        println!("{}", crate::models::ewam::finite::describe(t));
    }
    if bad.is_empty() {
        println!(
            "{}: all {} tensors finite",
            path.display(),
            file.tensors().len()
        );
    }
    crate::models::ewam::finite::verdict(&file, &bad)
}

/// `ewam info`'s cooperative-matrix line: the configurations the device was
/// opened with, `off (EWAM_COOP=off; ...)` when the adapter has some but the
/// switch keeps them off, else `none`.
fn cooperative_line(ctx: &Context) -> String {
    let list = |v: &[wgpu::CooperativeMatrixProperties]| {
        v.iter()
            .map(crate::context::describe_cooperative)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let used = ctx.cooperative_matrices();
    if !used.is_empty() {
        return format!("{} (requested)", list(used));
    }
    let adapter = ctx.adapter();
    if adapter
        .features()
        .contains(crate::context::COOPERATIVE_FEATURE)
    {
        let offered = adapter.cooperative_matrix_properties();
        if !offered.is_empty() {
            return format!("off (EWAM_COOP=off; the adapter has {})", list(&offered));
        }
    }
    "none".into()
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
    let ctx = open(choice)?;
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
    println!("cooperative matrices: {}", cooperative_line(&ctx));
    println!(
        "precision:    {} (GEMM {}){}",
        ctx.precision(),
        match ctx.precision() {
            Precision::F16 => "on the matrix units",
            Precision::F32 => "on the SIMT units",
        },
        if choice.precision.is_none() {
            ", the adapter's default"
        } else {
            ""
        }
    );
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
