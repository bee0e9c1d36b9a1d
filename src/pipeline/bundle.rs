//! A bundle's whole call (SPEC section 11) as one reusable engine: camera
//! image(s), an instruction and the robot state in, actions out.
//!
//! ```text
//! images[0] ─resize to canvas─> [-1, 1] ─> VAE encoder ──> cond [1, z, h, w] ─┐ copied into
//! images + prompt ─prepare─> Qwen3-VL ───────────────────> hidden [L, N, D] ──┤ the plan's inputs
//! state / noise / rtc arrays ─────────────────────────────────────────────────┴─> policy call
//! ```
//!
//! [`Pipeline`] is the policy [`Engine`] behind a [`FrontEnd`] (Qwen3-VL,
//! and with a bundle the VAE encoder, on the policy's [`Context`]); each
//! [`Pipeline::call`] is one observation (batch 1): the front end records
//! the VAE encoder's dispatches, then Qwen3-VL's, then the policy call into
//! ONE command buffer, submitted once: neither the condition latent nor the
//! hidden states leave the device. [`BundleEngine`] is the pipeline of a
//! bundle directory, with its VAE decoder for pictures of the predicted
//! future. `ewam infer --vl` is a pipeline without a VAE (the inputs file
//! carries `video.cond_latent`).

use std::sync::{Arc, Mutex};
use std::time::Instant;

use ewam_kernels::{Dispatch, Error, Result};

use super::cache::HiddenCache;
use super::front::{FrontEnd, FrontPass, Vae};
use crate::bundle::Bundle;
use crate::context::Context;
use crate::files::arrays::Arrays;
use crate::images::Rgb8;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::models::ewam::config::Config;
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{CallProfile, CallTiming, Engine, Profile, TimingSource};
use crate::models::qwen3vl::engine::VlEngine;
use crate::models::wan_vae::decoder_ref::Clip;
use crate::models::wan_vae::engine::{VaeDecoder, VaeEncoder};
use crate::PlanOptions;

/// The policy behind its front end, on one device.
pub struct Pipeline {
    /// The policy (its [`Context`] is the one all parts share: `engine.ctx`).
    pub engine: Engine,
    pub front: FrontEnd,
}

/// The three parts of a bundle on one device.
pub struct BundleEngine {
    pub bundle: Bundle,
    pub pipeline: Pipeline,
    /// The VAE encoder (also the pipeline's).
    vae: Arc<VaeEncoder>,
    /// The VAE decoder, loaded on first use ([`BundleEngine::decoder`]):
    /// four times the encoder's weights, needed only for pictures.
    decoder: Mutex<Option<Arc<VaeDecoder>>>,
}

impl std::fmt::Debug for BundleEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BundleEngine")
            .field("dir", &self.bundle.dir)
            .field("canvas", &self.bundle.canvas())
            .finish()
    }
}

/// One observation of a bundle call.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Camera images in prompt order (at least one): all go to Qwen3-VL,
    /// the first is also the VAE's condition frame.
    pub images: &'a [Rgb8],
    /// The instruction.
    pub prompt: &'a str,
    /// The non-front inputs: `action.state [1, state_dim]` (default zeros),
    /// optionally `video.noise`, `action.noise` (default: from `seed`),
    /// `rtc.prefix`/`rtc.delay`, `text.context` (cross-attention models);
    /// never `vl.*` nor `video.cond_latent` (the front end computes them).
    pub arrays: &'a Arrays,
    /// Names `arrays` in errors (the `--state` file, or a server's request).
    pub label: &'a str,
    /// Seed of the noise `arrays` does not carry.
    pub seed: u64,
}

/// How to run a call.
#[derive(Debug, Clone, Copy, Default)]
pub struct BundleOptions {
    pub plan: PlanOptions,
    /// Measure the parts ([`BundleProfile`]) instead of running the one
    /// submission: the VAE encoder and Qwen3-VL as separate timed
    /// submissions, then the policy call through the profiled path. Same
    /// outputs; slower (three waits instead of one), and the policy's
    /// non-finite checks are not run.
    pub profile: bool,
}

/// Where a call's time went (milliseconds, host clock unless noted).
#[derive(Debug, Clone, Default)]
pub struct BundleTiming {
    /// Host preparation before anything is submitted: resizing the first
    /// image to the canvas and scaling it to [-1, 1], Qwen3-VL's image
    /// preprocessing and tokenising (`VlEngine::prepare`), finding (on a
    /// new shape: building) the VAE and VL plans, and writing their inputs.
    pub prepare_ms: f64,
    /// The policy call's host split: `upload_ms` (the policy's inputs and
    /// tables), `gpu_ms` (submit to completion of the ONE submission:
    /// VAE encoder + Qwen3-VL + the policy's once pass and every flow step;
    /// `readback_ms` (outputs read back and checked). In profile mode
    /// `gpu_ms` is the host time of the whole profiled policy call (upload,
    /// its submission(s), readback) and the other two are 0.
    pub call: CallTiming,
    /// The per-part split; only in profile mode ([`BundleOptions::profile`]).
    pub profile: Option<BundleProfile>,
    /// N: the prompt's VL tokens (text and image tokens).
    pub vl_tokens: usize,
}
// Not in any figure: building the policy's plan on a call's first shape
// (inside `Engine::run_front`, before its timing starts); the VAE and VL
// plan builds are in `prepare_ms`.

impl BundleTiming {
    /// Prepare + upload + submission + readback: the call's host latency.
    pub fn total_ms(&self) -> f64 {
        self.prepare_ms + self.call.upload_ms + self.call.gpu_ms + self.call.readback_ms
    }
}

/// A profiled call's parts.
#[derive(Debug, Clone, Default)]
pub struct BundleProfile {
    /// How `vae_ms` and `vl_ms` were measured: GPU timestamps around each
    /// part's one compute pass when the adapter has timestamp queries, else
    /// the host clock around its own submission (submit and wait included).
    pub front_source: Option<TimingSource>,
    /// The VAE encoder on the canvas (one causal frame).
    pub vae_ms: f64,
    /// Qwen3-VL: vision tower, mergers, the language model's layers.
    pub vl_ms: f64,
    /// The policy: `once_ms` (once per call: time embeddings, the VL,
    /// text and condition K/V), `step_ms[j]` (flow step j), `tail_ms` (the
    /// phase head), with its own `source`.
    pub policy: CallProfile,
}

impl BundleProfile {
    /// VAE + VL + the policy's parts.
    pub fn total_ms(&self) -> f64 {
        self.vae_ms + self.vl_ms + self.policy.total_ms()
    }
}

impl Pipeline {
    /// `engine` behind `front` (whose models are on `engine.ctx`).
    pub fn new(engine: Engine, front: FrontEnd) -> Pipeline {
        Pipeline { engine, front }
    }

    /// The shared device context.
    pub fn ctx(&self) -> &Context {
        &self.engine.ctx
    }

    /// One call (batch 1): see the module documentation. With a VAE the
    /// front end computes `video.cond_latent` (the arrays must not carry
    /// it); without one the arrays do.
    pub fn call(
        &self,
        obs: &Observation<'_>,
        call: &CallOptions,
        options: BundleOptions,
    ) -> Result<(Outputs, BundleTiming)> {
        let t0 = Instant::now();
        let what = match self.front.vae {
            Some(_) => "bundle call",
            None => "VL call",
        };
        if obs.images.is_empty() {
            return Err(Error::arg(
                what,
                "--image",
                "required: at least one camera image (the first is the VAE's condition frame)",
            ));
        }
        let req = self.front.request(obs.images.to_vec(), obs.prompt)?;
        let cfg = self.engine.config();
        let on_device = self.front.vae.is_some();
        let masks = [req.image_mask()];
        let inputs =
            Inputs::from_arrays_front(cfg, obs.arrays, obs.seed, obs.label, &masks, on_device)?;
        if call.rtc.is_some() && inputs.rtc.is_none() {
            return Err(Error::arg(
                what,
                "--rtc",
                format!("{} has no `rtc.prefix`/`rtc.delay`", obs.label),
            ));
        }
        let ((out, timing), _) = self.front.run(self.ctx(), &[&req], |pass| {
            let prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
            let (out, call, profile) = match options.profile {
                false => {
                    let front = pass.front();
                    let run = self.engine.run_front(&inputs, call, options.plan, &front);
                    let (out, t) = match run {
                        Err(e @ Error::NonFinite { .. }) => {
                            return Err(pass.non_finite_source(self.ctx(), 0).unwrap_or(e))
                        }
                        other => other?,
                    };
                    (out, t, None)
                }
                true => {
                    let (out, t, p) = self.profiled(&inputs, call, options.plan, pass)?;
                    (out, t, Some(p))
                }
            };
            let timing = BundleTiming {
                prepare_ms,
                call,
                profile,
                vl_tokens: req.tokens(),
            };
            // One-off calls keep nothing: a pipeline's cache is disabled.
            Ok(((out, timing), vec![false]))
        })?;
        Ok((out, timing))
    }

    /// The profile mode's policy call: the VAE and Qwen3-VL as timed
    /// submissions of their own, then the policy through its profiled path.
    fn profiled(
        &self,
        inputs: &Inputs,
        call: &CallOptions,
        plan: PlanOptions,
        pass: &FrontPass<'_>,
    ) -> Result<(Outputs, CallTiming, BundleProfile)> {
        let ctx = self.ctx();
        let (vae_ms, vae_source) = match pass.vae.is_empty() {
            true => (0.0, None),
            false => {
                let (ms, s) = timed_pass(ctx, "wan-vae-encoder", pass.vae.iter().copied())?;
                (ms, Some(s))
            }
        };
        let (vl_ms, vl_source) = timed_pass(ctx, "qwen3-vl", pass.vl.iter().copied())?;
        // The front's results are on the device: the policy's submission
        // only copies them into its inputs.
        let t = Instant::now();
        let (out, policy) =
            self.engine
                .run_front_profiled(inputs, call, plan, &pass.results(), Profile::Passes)?;
        let timing = CallTiming {
            gpu_ms: t.elapsed().as_secs_f64() * 1e3,
            ..Default::default()
        };
        let profile = BundleProfile {
            front_source: Some(vae_source.unwrap_or(vl_source)),
            vae_ms,
            vl_ms,
            policy,
        };
        Ok((out, timing, profile))
    }

    /// One call in profile mode ([`BundleOptions::profile`]): the outputs
    /// and the split by part.
    pub fn profile(
        &self,
        obs: &Observation<'_>,
        call: &CallOptions,
    ) -> Result<(Outputs, BundleProfile)> {
        let options = BundleOptions {
            profile: true,
            ..Default::default()
        };
        let (out, t) = self.call(obs, call, options)?;
        let p = t
            .profile
            .ok_or_else(|| Error::Internal("a profiled call returned no profile".into()))?;
        Ok((out, p))
    }
}

impl BundleEngine {
    /// Load an opened bundle's parts onto `ctx` (`progress`: print upload
    /// progress).
    pub fn new(ctx: Context, bundle: Bundle, progress: bool) -> Result<BundleEngine> {
        let mut engine = Engine::new(ctx, &bundle.policy, progress)?;
        let vl = Arc::new(VlEngine::open(&engine.ctx, &bundle.vl_dir, progress)?);
        engine.attach_vl(&vl)?;
        let vae = Arc::new(VaeEncoder::open(&engine.ctx, &bundle.vae_dir)?);
        let canvas = bundle.canvas();
        let enc = Vae {
            enc: vae.clone(),
            canvas,
        };
        let front = FrontEnd::new(vl, Some(enc), 1, HiddenCache::disabled());
        Ok(BundleEngine {
            bundle,
            pipeline: Pipeline::new(engine, front),
            vae,
            decoder: Mutex::new(None),
        })
    }

    /// [`Bundle::open`] then [`BundleEngine::new`].
    pub fn open(ctx: Context, dir: &std::path::Path, progress: bool) -> Result<BundleEngine> {
        BundleEngine::new(ctx, Bundle::open(dir)?, progress)
    }

    /// The shared device context.
    pub fn ctx(&self) -> &Context {
        self.pipeline.ctx()
    }

    /// The policy.
    pub fn engine(&self) -> &Engine {
        &self.pipeline.engine
    }

    /// The front end (Qwen3-VL and the VAE encoder).
    pub fn front(&self) -> &FrontEnd {
        &self.pipeline.front
    }

    /// Qwen3-VL.
    pub fn vl(&self) -> &VlEngine {
        &self.pipeline.front.vl
    }

    /// The VAE encoder.
    pub fn vae(&self) -> &VaeEncoder {
        &self.vae
    }

    /// The policy's configuration.
    pub fn config(&self) -> &Config {
        self.bundle.config()
    }

    /// The VAE canvas `(height, width)` the first image is resized to.
    pub fn canvas(&self) -> (usize, usize) {
        self.bundle.canvas()
    }

    /// The bundle's VAE decoder on the shared device, loaded once.
    pub fn decoder(&self) -> Result<Arc<VaeDecoder>> {
        let mut slot = self
            .decoder
            .lock()
            .map_err(|_| Error::Internal("VAE decoder slot lock poisoned".into()))?;
        if let Some(d) = slot.as_ref() {
            return Ok(d.clone());
        }
        let d = Arc::new(VaeDecoder::open(self.ctx(), &self.bundle.vae_dir)?);
        *slot = Some(d.clone());
        Ok(d)
    }

    /// Sample 0's predicted future latent of `outputs` decoded to frames
    /// `[3, H, W]` in [-1, 1] (`1 + 4 (future_frames - 1)` of them for
    /// Wan2.2).
    pub fn decode_future(&self, outputs: &Outputs) -> Result<Clip> {
        let v = &self.config().video;
        let shape = [
            v.latent_channels,
            v.future_frames,
            v.latent_height,
            v.latent_width,
        ];
        let n: usize = shape.iter().product();
        let latent = outputs.future_latent.get(..n).ok_or_else(|| {
            Error::shape(
                "bundle future decode",
                "video.future_latent",
                format!("{shape:?} per sample"),
                &[outputs.future_latent.len()],
            )
        })?;
        self.decoder()?.decode(self.ctx(), latent, shape)
    }
}

/// Check the non-front arrays of an observation for a policy `cfg` before
/// anything is loaded (names, shapes, no `vl.*`, no `video.cond_latent`):
/// [`Pipeline::call`] checks them again against its prompt's length.
pub fn check_arrays(cfg: &Config, arrays: &Arrays, label: &str) -> Result<()> {
    Inputs::from_arrays_front(cfg, arrays, 0, label, &[vec![0]], true).map(|_| ())
}

/// Run `dispatches` as one compute pass in their own submission and time
/// it: GPU timestamps at the pass's beginning and end when the device has
/// timestamp queries, else the host clock around submit and wait.
pub fn timed_pass<'d>(
    ctx: &Context,
    label: &str,
    dispatches: impl IntoIterator<Item = &'d Dispatch>,
) -> Result<(f64, TimingSource)> {
    let (ms, stamps) = ctx.time_pass(label, dispatches)?;
    let source = if stamps {
        TimingSource::Timestamps
    } else {
        TimingSource::HostSubmits
    };
    Ok((ms, source))
}
