//! The model side of the server: the only part of it that names
//! `crate::models` (the rest names the model types it needs through the
//! re-exports here).
//!
//! [`start`] opens the front ends on the policy's device, builds and warms
//! up the plans, and starts the GPU worker thread ([`batch`]), which owns
//! the [`Engine`] and batches. The transport sees only the [`Handle`] it
//! returns: raw observation bytes go in ([`Handle::parse`] checks them into
//! an [`observation::Request`], the validated request, with its pixels
//! preprocessed), the validated request is queued for the worker over a
//! channel ([`Handle::submit`], a one-shot reply), and the worker's reply
//! comes back encoded ([`Handle::encode_reply`]) or as an error text.
//!
//! Pixels (SPEC section 11, "Serving with pixels"): with `--vl DIR` (a
//! Qwen3-VL checkpoint whose width and layers fit the policy) the server
//! also accepts `observation/image`, `observation/wrist_image` and `prompt`
//! in place of `vl/hidden` (see [`pixels`]); Qwen3-VL runs on the same
//! device in the policy call's command buffer (see [`front`]), with a cache
//! of the hidden states of repeated observations (`--vl-cache N`). With a
//! bundle (`--bundle DIR`; the CLI opens it with
//! [`crate::bundle::Bundle::open`] and sets [`ServeOptions::vl`] and
//! [`ServeOptions::vae`]) the Wan2.2 VAE encoder also turns
//! `observation/image` (resized to the canvas) into `video.cond_latent` on
//! the device, its dispatches first in the same front-end pass.

pub mod batch;
pub mod observation;
pub mod pixels;

use std::path::Path;
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Instant;

use tokio::sync::oneshot;

use self::batch::{BatchConfig, Job, Reply, Stats};
use self::observation::{Limits, Request};
use super::metadata::metadata;
use super::options::ServeOptions;
use super::wire::{self, f32_ndarray, map, FieldError};
use crate::models::ewam::call::CallOptions;
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{PlanOptions, PlanShape, DEFAULT_MAX_STEPS};
use crate::models::qwen3vl::engine::VlEngine;
use crate::models::qwen3vl::prompt::Tokenizer;
use crate::models::wan_vae::config::WanVaeConfig;
use crate::models::wan_vae::engine::VaeEncoder;
use crate::pipeline::{FrontEnd, HiddenCache, Vae};
use crate::{Error, Result};

pub use crate::models::ewam::flow::{Rtc, RtcMode};
pub use crate::models::ewam::{Config, Engine};

/// A queued request's answer: the worker's reply, or the text of its error;
/// a closed channel when the worker stopped.
pub type Pending = oneshot::Receiver<std::result::Result<Reply, String>>;

/// What the connections need once the model is ready: the boundary between
/// the transport and the models.
pub struct Handle {
    cfg: Config,
    limits: Limits,
    /// The front end (`--vl`): the connections prepare pixel observations.
    vl: Option<Arc<VlEngine>>,
    /// The bundle's VAE configuration and canvas (`--bundle`): the
    /// connections resize the camera image for it.
    vae: Option<(WanVaeConfig, (usize, usize))>,
    metadata: Vec<u8>,
    message_limit: usize,
    jobs: mpsc::Sender<Job>,
    /// Decoded image bytes held over every connection
    /// ([`pixels::PIXEL_BUDGET_BYTES`]).
    pixels: Arc<pixels::PixelBudget>,
}

impl Handle {
    /// The metadata message sent on connect (encoded).
    pub fn metadata(&self) -> &[u8] {
        &self.metadata
    }

    /// The most bytes a message (and a frame) may have.
    pub fn message_limit(&self) -> usize {
        self.message_limit
    }

    /// Whether [`Handle::parse`] preprocesses pixels (tokenising, resizing,
    /// patches: CPU work to keep off the async threads).
    pub fn preprocesses(&self) -> bool {
        self.vl.is_some()
    }

    /// Parse and check one observation message into a validated request.
    pub fn parse(&self, bytes: &[u8]) -> std::result::Result<Request, FieldError> {
        match &self.vl {
            None => observation::parse(&self.cfg, &self.limits, bytes),
            Some(vl) => {
                let px = pixels::Pixels {
                    vl,
                    vae: self.vae.as_ref().map(|(c, hw)| (c, *hw)),
                    budget: &self.pixels,
                };
                observation::parse_with(&self.cfg, &self.limits, Some(&px), bytes)
            }
        }
    }

    /// Queue a validated request for the worker (it arrives now); `None`
    /// when the worker has stopped.
    pub fn submit(&self, request: Request) -> Option<Pending> {
        let (tx, rx) = oneshot::channel();
        let job = Job {
            inputs: request.inputs,
            key: request.key,
            front: request.front,
            telemetry: request.telemetry,
            arrived: Instant::now(),
            reply: tx,
        };
        self.jobs.send(job).ok().map(|_| rx)
    }

    /// The reply message to one observation.
    pub fn encode_reply(&self, r: &Reply) -> Vec<u8> {
        encode_reply(&self.cfg, r, self.vl.as_ref().map(|v| &v.tokenizer))
    }
}

/// Open the front ends of `opts` on `engine`'s device, build the plans for
/// batch sizes `1..=max_batch` at `vl_tokens` VL rows, one warm-up call each,
/// and start the GPU worker ("ewam-gpu", counting into `stats`): the handle
/// the connections hand requests to, and the worker's thread (it stops once
/// every handle is gone). `None` when `stopped()` turned true during the
/// warm-up.
pub(super) fn start(
    mut engine: Engine,
    opts: &ServeOptions,
    stopped: impl Fn() -> bool,
    stats: Arc<Stats>,
) -> Result<Option<(Handle, JoinHandle<()>)>> {
    let cfg = engine.config().clone();
    opts.validate(&cfg)?;
    let vl = match &opts.vl {
        None => None,
        Some(dir) => Some(Arc::new(open_front(&engine, dir)?)),
    };
    if let Some(vl) = &vl {
        engine.attach_vl(vl)?;
    }
    let vae = match (&opts.vae, &vl) {
        (Some(dir), Some(vl)) => Some(open_vae(&engine, vl, dir)?),
        _ => None,
    };
    if !warm_up(&engine, opts, stopped)? {
        return Ok(None);
    }
    let message_limit = opts.message_limit(&cfg);
    let canvas = vae.as_ref().map(|v| v.canvas);
    let adapter = engine.ctx.describe();
    let metadata = wire::encode(&metadata(&cfg, &adapter, opts, message_limit, canvas));
    let vae_host = vae.as_ref().map(|v| (v.enc.cfg.clone(), v.canvas));
    let front = vl.as_ref().map(|vl| {
        let cache = HiddenCache::new(opts.vl_cache, opts.vl_cache_bytes);
        FrontEnd::new(vl.clone(), vae, opts.max_batch, cache)
    });
    let (tx, rx) = mpsc::channel::<Job>();
    let batch_cfg = BatchConfig {
        max_batch: opts.max_batch,
        window: opts.batch_window,
        steps: opts.steps,
        rtc: opts.rtc,
    };
    let worker = std::thread::Builder::new()
        .name("ewam-gpu".into())
        .spawn(move || batch::worker(engine, front, batch_cfg, rx, stats))
        .map_err(|e| Error::Internal(format!("GPU worker thread: {e}")))?;
    let handle = Handle {
        cfg,
        limits: opts.limits(),
        vl,
        vae: vae_host,
        metadata,
        message_limit,
        jobs: tx,
        pixels: pixels::PixelBudget::new(pixels::PIXEL_BUDGET_BYTES),
    };
    Ok(Some((handle, worker)))
}

/// Build and warm up every plan of the precomputed VL rows (plans of
/// pixel observations, whose VL rows are their prompts' N, are built on
/// first use); `false` if `stopped()` turned true meanwhile.
fn warm_up(engine: &Engine, opts: &ServeOptions, stopped: impl Fn() -> bool) -> Result<bool> {
    let cfg = engine.config();
    if cfg.video.cross_attn {
        // Text-context rows are part of a plan's shape: with cross-attention
        // they vary per request and those plans are built on first use.
        return Ok(true);
    }
    let t = Instant::now();
    for b in 1..=opts.max_batch {
        if stopped() {
            return Ok(false);
        }
        let shape = PlanShape {
            batch: b,
            vl_tokens: opts.vl_tokens,
            text_len: 0,
            max_steps: opts.steps.max(DEFAULT_MAX_STEPS),
        };
        engine.plan(shape, PlanOptions::default())?;
        let warm = Inputs::synthetic(cfg, b, opts.vl_tokens, 0);
        let call = CallOptions {
            steps: opts.steps,
            ..Default::default()
        };
        engine.run(&warm, &call)?;
    }
    eprintln!(
        "ewam serve: {} plans built and warmed up in {:.2} s",
        opts.max_batch,
        t.elapsed().as_secs_f64()
    );
    Ok(true)
}

/// Open the Qwen3-VL checkpoint `dir` on the policy's device and check that
/// it fits the policy (width and layers).
fn open_front(engine: &Engine, dir: &Path) -> Result<VlEngine> {
    let t = Instant::now();
    let vl = VlEngine::open(&engine.ctx, dir, false)?;
    crate::bundle::check_vl_fits(engine.config(), &vl.cfg, dir)?;
    // One call on a small synthetic image compiles the front end's
    // pipelines, so a first pixel request pays only its own plan's build.
    let f = vl.image.factor();
    let req = vl.prepare(&[crate::images::gradient_image(2 * f, 2 * f)?], "warm up")?;
    vl.run(&engine.ctx, &req)?;
    eprintln!(
        "ewam serve: Qwen3-VL front end {} loaded and warmed up ({:.1} MiB of weights, {:.2} s)",
        dir.display(),
        vl.weight_bytes as f64 / (1 << 20) as f64,
        t.elapsed().as_secs_f64()
    );
    Ok(vl)
}

/// Open the Wan2.2 VAE directory `dir` (a bundle's `vae/`) on the policy's
/// device, check that the parts agree (as [`crate::bundle::Bundle::open`]
/// does), and build and run its first plan of the canvas once (the warm-up
/// before `/healthz` answers 200).
fn open_vae(engine: &Engine, vl: &VlEngine, dir: &Path) -> Result<Vae> {
    let t = Instant::now();
    let cfg = engine.config();
    let enc = VaeEncoder::open(&engine.ctx, dir)?;
    let parent = dir.parent().unwrap_or(dir);
    crate::bundle::check_parts(parent, cfg, &vl.cfg, &enc.cfg)?;
    let canvas = crate::bundle::canvas(cfg, &enc.cfg);
    let vae = Vae {
        enc: Arc::new(enc),
        canvas,
    };
    vae.warm_up(&engine.ctx)?;
    eprintln!(
        "ewam serve: Wan2.2 VAE encoder {} loaded and warmed up (canvas {} x {}, {:.2} s)",
        dir.display(),
        canvas.0,
        canvas.1,
        t.elapsed().as_secs_f64()
    );
    Ok(vae)
}

/// The reply to one observation; with a decoder, `subtask_tokens` (int32)
/// and, when a tokenizer is at hand (`--vl`, `--bundle`), the `subtask`
/// text.
pub fn encode_reply(cfg: &Config, r: &Reply, tokenizer: Option<&Tokenizer>) -> Vec<u8> {
    let t = &r.timing;
    let mut entries = vec![
        (
            "actions",
            f32_ndarray(&[cfg.action.chunk, cfg.action.action_dim], &r.action),
        ),
        ("phase", rmpv::Value::F32(r.phase)),
        (
            "server_timing",
            map(vec![
                ("infer_ms", rmpv::Value::F64(t.infer_ms)),
                ("gpu_ms", rmpv::Value::F64(t.gpu_ms)),
                ("queue_ms", rmpv::Value::F64(t.queue_ms)),
                ("batch_size", rmpv::Value::from(t.batch_size as u64)),
            ]),
        ),
    ];
    if let Some(ids) = &r.subtask_tokens {
        entries.push(("subtask_tokens", wire::i32_ndarray(&[ids.len()], ids)));
        let text = tokenizer.map(|t| {
            let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
            t.decode(&ids).unwrap_or_else(|e| format!("<{e}>"))
        });
        if let Some(text) = text {
            entries.push(("subtask", wire::s(&text)));
        }
    }
    if let Some(a) = &r.allocation {
        let (steps, layers) = (a.steps, cfg.layers);
        entries.push((
            "attention/allocation",
            f32_ndarray(&[steps, layers, 5], &a.actions),
        ));
        entries.push((
            "attention/allocation_queries",
            f32_ndarray(&[steps, layers, 4, 5], &a.queries),
        ));
    }
    wire::encode(&map(entries))
}
