//! `ewam serve`: the openpi-compatible WebSocket policy server
//! ([`crate::serve`]) on a weights file or a bundle.

use super::common::RtcArgs;
use crate::context::{AdapterChoice, Context};
use crate::models::ewam::WeightFile;
use crate::{Error, Result};
use std::path::PathBuf;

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
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "vl"])]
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
    #[command(flatten)]
    pub rtc: RtcArgs,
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
    #[arg(long, default_value_t = crate::pipeline::front::DEFAULT_VL_CACHE, value_name = "N")]
    pub vl_cache: usize,
}

/// `ewam serve`: load once, build plans, serve until interrupted.
pub fn run(choice: &AdapterChoice, args: &ServeArgs) -> Result<()> {
    let (file, vl, vae) = match (&args.bundle, &args.weights) {
        (Some(dir), _) => {
            let b = crate::bundle::Bundle::open(dir)?;
            if args.check_weights {
                b.check_weights()?;
            }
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
    if args.check_weights && args.bundle.is_none() {
        crate::files::finite::check(&file)?;
        if let Some(dir) = &vl {
            let ck = crate::models::qwen3vl::weights::Checkpoint::open(dir)?;
            crate::files::finite::check(&ck)?;
        }
    }
    let cfg = file.config().clone();
    let shape = crate::models::ewam::bounds::Shape {
        batch: ("--max-batch", args.max_batch),
        vl_tokens: ("--vl-tokens", args.vl_tokens),
        text_len: ("--max-text-len", args.max_text_len),
        steps: ("--steps", args.steps.max(crate::DEFAULT_MAX_STEPS)),
    };
    crate::models::ewam::bounds::check_shape(&cfg, "serve", &shape)?;
    let rtc = args.rtc.options("serve")?;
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
        vl_cache_bytes: crate::pipeline::front::DEFAULT_VL_CACHE_BYTES,
        vae,
    };
    // Bind first: a bad address or one in use fails before the model loads.
    let mut server = crate::serve::Server::bind(&opts, true)?;
    eprintln!(
        "ewam serve: bound to {}; loading the model and warming up (GET /healthz answers 503 until ready)",
        server.local_addr()
    );
    let ctx = Context::with_choice(choice)?;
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
