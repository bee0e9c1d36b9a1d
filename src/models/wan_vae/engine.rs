//! The Wan2.2 VAE on the device: a diffusers directory's encoder or decoder
//! weights uploaded once ([`upload_all`]: stored dtype, or f16 under the f16
//! precision).
//!
//! [`VaeEncoder`]: one recording per image size ([`super::forward::record`]),
//! run as one dispatch list.
//!
//! ```text
//! image [3, H, W] ─write─> encoder dispatches ─> quant, cond ─download─> mu, cond_latent
//! ```
//!
//! [`VaeDecoder`]: one plan per latent size `(h, w)`, cached
//! ([`super::dec_forward::record`]: a first-chunk and a later-chunk list
//! sharing the causal caches), run chunk by chunk:
//!
//! ```text
//! latent [z, T, h, w] (normalised) ─host: z * std + mean─> frame 0 ─write─> clear caches, FIRST list
//!   ─download─> 1 frame;  frame i > 0 ─write─> LATER list ─download─> ft frames   => [3, 1 + ft (T - 1), H, W]
//! ```

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ewam_kernels::{Error, Result, Tensor};

use super::config::WanVaeConfig;
use super::dec_forward::{self, DecBufs, FIRST, LATER};
use super::decoder_ref::{denormalise, Clip};
use super::forward::{record, EncBufs, MAIN};
use super::reference::Feature;
use super::weights::{build_decoder, build_encoder, VaeDir};
use crate::context::Context;
use crate::graph::{resolve, Graph, Layout, PlanCache, Resolved, Val};
use crate::models::ewam::device::{upload_all, Stored};

/// An encoding's results, read back.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// `[z, h, w]`: the latent distribution's mode.
    pub mu: Feature,
    /// `(mu - latents_mean) / latents_std`, `[z, h, w]`.
    pub cond_latent: Feature,
}

/// A resolved recording for one image size.
pub struct EncPlan {
    pub hw: (usize, usize),
    bufs: EncBufs,
    resolved: Resolved,
}

impl std::fmt::Debug for EncPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EncPlan")
            .field("hw", &self.hw)
            .field(
                "dispatches",
                &self.resolved.lists.iter().map(Vec::len).sum::<usize>(),
            )
            .finish()
    }
}

/// Encoder plans kept per image size (beyond this the least recently used
/// plan no caller holds is dropped, [`PlanCache`]).
pub const MAX_PLANS: usize = 4;

/// A plan shared between callers (a server's workers lock it per call).
pub type SharedEncPlan = Arc<Mutex<EncPlan>>;

/// The encoder on one device.
pub struct VaeEncoder {
    pub cfg: WanVaeConfig,
    tensors: HashMap<String, Tensor>,
    /// Keyed by `(height, width, slot)` (slot `k` encodes a call's `k`-th
    /// image of that size).
    plans: PlanCache<(usize, usize, usize), Mutex<EncPlan>>,
}

impl EncPlan {
    /// Every launch, in order (for a caller's own command buffer: the
    /// bundle's one submission).
    pub fn dispatches(&self) -> &[ewam_kernels::Dispatch] {
        &self.resolved.lists[0]
    }

    /// Write the image `[3, H, W]` (values in [-1, 1]) into the plan's
    /// input buffer.
    pub fn upload(&self, ctx: &Context, image: &Feature) -> Result<()> {
        if (image.c, image.h, image.w) != (3, self.hw.0, self.hw.1) {
            return Err(Error::shape(
                "wan vae encode",
                "image",
                format!("[3, {}, {}] (the plan's size)", self.hw.0, self.hw.1),
                &[image.c, image.h, image.w],
            ));
        }
        let t = self.resolved.env.t(&self.bufs.image)?;
        ctx.write_bytes(&t, bytemuck::cast_slice(&image.data))
    }

    /// The device tensor the dispatches leave `cond_latent [1, z, h, w]` in.
    pub fn cond(&self) -> Result<Tensor> {
        Ok(self.resolved.env.t(&self.bufs.cond)?.clone())
    }
}

impl std::fmt::Debug for VaeEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VaeEncoder")
            .field("base_dim", &self.cfg.base_dim)
            .field("z_dim", &self.cfg.z_dim)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl VaeEncoder {
    /// Load a diffusers `AutoencoderKLWan` directory (strict schema) and
    /// upload the encoder's tensors as the policy's weights are
    /// ([`upload_all`]: in their stored dtype, or as f16 under the f16
    /// precision).
    pub fn open(ctx: &Context, dir: &Path) -> Result<VaeEncoder> {
        let vae = VaeDir::open(dir)?;
        let cfg = vae.config().clone();
        let mut names = Vec::new();
        build_encoder(&cfg, &mut |name: &str, _: &[usize]| -> Result<()> {
            names.push(name.to_string());
            Ok(())
        })?;
        let tensors = upload(ctx, &vae, &names, "uploading VAE encoder weights")?;
        Ok(VaeEncoder {
            cfg,
            tensors,
            plans: PlanCache::new("VAE encoder", MAX_PLANS),
        })
    }

    /// The cached plan for `height x width` images, built on first use (at
    /// most [`MAX_PLANS`] kept, the least recently used that no caller
    /// holds dropped).
    pub fn plan(&self, ctx: &Context, height: usize, width: usize) -> Result<SharedEncPlan> {
        self.plan_slot(ctx, height, width, 0)
    }

    /// [`Self::plan`] of slot `slot`: a plan of its own for the `slot`-th
    /// image of one call.
    pub fn plan_slot(
        &self,
        ctx: &Context,
        height: usize,
        width: usize,
        slot: usize,
    ) -> Result<SharedEncPlan> {
        self.plans.get_or_build(&(height, width, slot), || {
            Ok(Mutex::new(self.build_plan(ctx, height, width)?))
        })
    }

    /// Keep at least `n` plans cached ([`PlanCache::reserve`]).
    pub fn reserve_plans(&self, n: usize) {
        self.plans.reserve(n);
    }

    /// Record and resolve the encoder for `height x width` images.
    pub fn build_plan(&self, ctx: &Context, height: usize, width: usize) -> Result<EncPlan> {
        self.build_plan_with(ctx, height, width, false)
    }

    /// [`Self::build_plan`], keeping the intermediates when `trace`.
    pub fn build_plan_with(
        &self,
        ctx: &Context,
        height: usize,
        width: usize,
        trace: bool,
    ) -> Result<EncPlan> {
        let mut g = Graph::new();
        let w = build_encoder(&self.cfg, &mut device_get(&self.tensors, &mut g))?;
        let in_user_terms = |e| {
            crate::graph::limit_in_user_terms(
                e,
                ("VAE encoder", "image size"),
                &format!("a {width} x {height} image"),
                "encode a smaller canvas (--height/--width)",
            )
        };
        let bufs = record(&mut g, &self.cfg, &w, height, width, trace).map_err(in_user_terms)?;
        let layout = Layout {
            lists: vec![(MAIN, vec![MAIN])],
        };
        let resolved = resolve(ctx, &g, &layout, "wan-vae-encoder").map_err(in_user_terms)?;
        Ok(EncPlan {
            hw: (height, width),
            bufs,
            resolved,
        })
    }

    /// Encode one image `[3, H, W]` (values in [-1, 1]) on the cached plan
    /// of its size.
    pub fn encode(&self, ctx: &Context, image: &Feature) -> Result<Encoded> {
        let plan = self.plan(ctx, image.h, image.w)?;
        let plan = plan
            .lock()
            .map_err(|_| Error::Internal("VAE plan lock poisoned".into()))?;
        self.run(ctx, &plan, image)
    }

    /// Encode one image keeping every intermediate (named like the
    /// fixtures' keys: `enc.patchify`, `enc.conv_in`, `enc.down.{i}`,
    /// `enc.mid`, `enc.out`).
    pub fn encode_trace(
        &self,
        ctx: &Context,
        image: &Feature,
    ) -> Result<(Encoded, Vec<(String, Feature)>)> {
        let plan = self.build_plan_with(ctx, image.h, image.w, true)?;
        let out = self.run(ctx, &plan, image)?;
        let env = &plan.resolved.env;
        let mut trace = Vec::with_capacity(plan.bufs.trace.len());
        for (name, v) in &plan.bufs.trace {
            trace.push((name.clone(), feature(v, ctx.download(&env.t(v)?)?)?));
        }
        Ok((out, trace))
    }

    /// Run `plan` on `image`.
    pub fn run(&self, ctx: &Context, plan: &EncPlan, image: &Feature) -> Result<Encoded> {
        plan.upload(ctx, image)?;
        let env = &plan.resolved.env;
        let b = &plan.bufs;
        ctx.run("wan-vae-encoder", plan.dispatches())?;
        let z = self.cfg.z_dim;
        let quant = feature(&b.quant, ctx.download(&env.t(&b.quant)?)?)?;
        let cond_latent = feature(&b.cond, ctx.download(&env.t(&b.cond)?)?)?;
        Ok(Encoded {
            mu: quant.channels(z),
            cond_latent,
        })
    }
}

/// A downloaded `[1, C, h, w]` buffer as a feature.
fn feature(v: &Val, data: Vec<f32>) -> Result<Feature> {
    match *v.shape.as_slice() {
        [1, c, h, w] => Feature::new(c, h, w, data),
        _ => Err(Error::shape(
            "wan vae encode",
            "output",
            "[1, C, h, w]",
            &v.shape,
        )),
    }
}

/// Upload the tensors `names` of `vae` ([`upload_all`]).
fn upload(
    ctx: &Context,
    vae: &VaeDir,
    names: &[String],
    what: &str,
) -> Result<HashMap<String, Tensor>> {
    let infos = names
        .iter()
        .map(|n| vae.info(n))
        .collect::<Result<Vec<_>>>()?;
    let stored: Vec<Stored<'_>> = infos
        .iter()
        .map(|t| Stored {
            name: &t.name,
            shape: &t.shape,
            dtype: t.dtype,
            bytes: t.end - t.start,
        })
        .collect();
    let read = |name: &str| vae.read_bytes(name);
    let (tensors, _) = upload_all(ctx, what, &stored, &[], read, false)?;
    Ok(tensors)
}

/// A `get` for [`build_encoder`] / [`build_decoder`] that declares each
/// uploaded tensor as an external of `g`.
fn device_get<'a>(
    tensors: &'a HashMap<String, Tensor>,
    g: &'a mut Graph,
) -> impl FnMut(&str, &[usize]) -> Result<Val> + 'a {
    move |name, _| {
        let t = tensors.get(name).ok_or_else(|| Error::Tensor {
            file: "Wan VAE device weights".into(),
            name: name.into(),
            message: "not uploaded".into(),
        })?;
        Ok(g.external(t))
    }
}

/// A resolved decoder recording for one latent size.
pub struct DecPlan {
    /// Latent `(h, w)`.
    pub hw: (usize, usize),
    bufs: DecBufs,
    resolved: Resolved,
}

impl std::fmt::Debug for DecPlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DecPlan")
            .field("hw", &self.hw)
            .field("first", &self.resolved.lists[0].len())
            .field("later", &self.resolved.lists[1].len())
            .field("caches", &self.bufs.caches.len())
            .finish()
    }
}

impl DecPlan {
    /// Device bytes of the plan by class (caches, temporaries, persistent).
    pub fn memory(&self) -> crate::graph::Memory {
        self.resolved.memory
    }
    /// Dispatches of the first-chunk and the later-chunk lists.
    pub fn dispatch_counts(&self) -> (usize, usize) {
        (self.resolved.lists[0].len(), self.resolved.lists[1].len())
    }
}

/// A cached plan; its mutex is held for a whole decode (the caches are
/// state).
pub type SharedPlan = Arc<Mutex<DecPlan>>;

/// Most decoder plans (latent sizes) kept at once.
pub const MAX_DEC_PLANS: usize = 4;

/// The decoder (and `post_quant_conv`) on one device.
pub struct VaeDecoder {
    pub cfg: WanVaeConfig,
    tensors: HashMap<String, Tensor>,
    /// Plans by latent `(h, w)`, most recently used last.
    plans: PlanCache<(usize, usize), Mutex<DecPlan>>,
}

impl std::fmt::Debug for VaeDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VaeDecoder")
            .field("decoder_base_dim", &self.cfg.decoder_base_dim)
            .field("z_dim", &self.cfg.z_dim)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

fn dec_err(argument: &str, expected: String, actual: &[usize]) -> Error {
    Error::shape("wan vae decode", argument, expected, actual)
}

impl VaeDecoder {
    /// Load a diffusers `AutoencoderKLWan` directory (strict schema) and
    /// upload `post_quant_conv` and the decoder's tensors ([`upload_all`]).
    pub fn open(ctx: &Context, dir: &Path) -> Result<VaeDecoder> {
        let vae = VaeDir::open(dir)?;
        let cfg = vae.config().clone();
        let mut names = Vec::new();
        build_decoder(&cfg, &mut |name: &str, _: &[usize]| -> Result<()> {
            names.push(name.to_string());
            Ok(())
        })?;
        let tensors = upload(ctx, &vae, &names, "uploading VAE decoder weights")?;
        Ok(VaeDecoder {
            cfg,
            tensors,
            plans: PlanCache::new("VAE decoder", MAX_DEC_PLANS),
        })
    }

    /// Output frames of `t` latent frames: `1 + ft (t - 1)` (0 for 0).
    pub fn out_frames(&self, t: usize) -> usize {
        out_frames(&self.cfg, t)
    }

    /// Record and resolve the decoder for `lh x lw` latent frames; with
    /// `trace`, chunk 0's intermediates are kept (`decode_trace`).
    pub fn build_plan_with(
        &self,
        ctx: &Context,
        lh: usize,
        lw: usize,
        trace: bool,
    ) -> Result<DecPlan> {
        let mut g = Graph::new();
        let w = build_decoder(&self.cfg, &mut device_get(&self.tensors, &mut g))?;
        let in_user_terms = |e| {
            crate::graph::limit_in_user_terms(
                e,
                ("VAE decoder", "latent size"),
                &format!("a {lw} x {lh} latent"),
                "decode a smaller latent",
            )
        };
        let bufs =
            dec_forward::record(&mut g, &self.cfg, &w, lh, lw, trace).map_err(in_user_terms)?;
        let layout = Layout {
            lists: vec![(FIRST, vec![FIRST]), (LATER, vec![LATER])],
        };
        let resolved = resolve(ctx, &g, &layout, "wan-vae-decoder").map_err(in_user_terms)?;
        Ok(DecPlan {
            hw: (lh, lw),
            bufs,
            resolved,
        })
    }

    /// The cached plan for `lh x lw` latents (built on first use; at most
    /// [`MAX_DEC_PLANS`] kept, the least recently used that no caller holds
    /// dropped).
    pub fn plan(&self, ctx: &Context, lh: usize, lw: usize) -> Result<SharedPlan> {
        self.plans.get_or_build(&(lh, lw), || {
            Ok(Mutex::new(self.build_plan_with(ctx, lh, lw, false)?))
        })
    }

    /// Decode a normalised latent `[z, T, h, w]` (`shape`; one sample of
    /// `video.cond_latent` / `video.future_latent`) to frames
    /// `[3, 1 + ft (T - 1), 16 h, 16 w]` in [-1, 1]: `z * std + mean` on the
    /// host, then one chunk per latent frame through the cached plan.
    pub fn decode(&self, ctx: &Context, latent: &[f32], shape: [usize; 4]) -> Result<Clip> {
        let z = self.denormalised(latent, shape)?;
        let plan = self.plan(ctx, shape[2], shape[3])?;
        let plan = plan
            .lock()
            .map_err(|_| Error::Internal("VAE decoder plan lock poisoned".into()))?;
        self.run(ctx, &plan, &z)
    }

    /// [`Self::decode`] on a fresh traced plan, also returning chunk 0's
    /// intermediates named like the fixtures' keys (`dec1.post_quant`,
    /// `dec1.conv_in`, `dec1.mid`, `dec1.up.{i}`, `dec1.out`), one frame each.
    pub fn decode_trace(
        &self,
        ctx: &Context,
        latent: &[f32],
        shape: [usize; 4],
    ) -> Result<(Clip, Vec<(String, Clip)>)> {
        let z = self.denormalised(latent, shape)?;
        let plan = self.build_plan_with(ctx, shape[2], shape[3], true)?;
        let out = self.run(ctx, &plan, &z)?;
        let env = &plan.resolved.env;
        let mut trace = Vec::with_capacity(plan.bufs.trace.len());
        for (name, v) in &plan.bufs.trace {
            trace.push((name.clone(), clip_of(v, ctx.download(&env.t(v)?)?)?));
        }
        Ok((out, trace))
    }

    /// The checked latent as a clip, `z * std + mean`.
    fn denormalised(&self, latent: &[f32], shape: [usize; 4]) -> Result<Clip> {
        let [c, t, h, w] = shape;
        if c != self.cfg.z_dim {
            let want = format!("[{}, T, h, w] (z_dim channels)", self.cfg.z_dim);
            return Err(dec_err("latent", want, &shape));
        }
        if t == 0 || h == 0 || w == 0 {
            let want = "at least one frame of at least 1 x 1".to_string();
            return Err(dec_err("latent", want, &shape));
        }
        let n = c
            .checked_mul(t)
            .and_then(|v| v.checked_mul(h))
            .and_then(|v| v.checked_mul(w));
        if n != Some(latent.len()) {
            let want = format!("{c} * {t} * {h} * {w} values for {shape:?}");
            return Err(dec_err("latent", want, &[latent.len()]));
        }
        let clip = Clip::from_cthw(latent, shape)?;
        denormalise(&clip, &self.cfg.latents_mean, &self.cfg.latents_std)
    }

    /// Run `plan` on the denormalised latent `z`: the caches cleared and the
    /// first list on frame 0, the later list on each further frame.
    fn run(&self, ctx: &Context, plan: &DecPlan, z: &Clip) -> Result<Clip> {
        if (z.h, z.w) != plan.hw {
            let want = format!("[z, T, {}, {}] (the plan's size)", plan.hw.0, plan.hw.1);
            return Err(dec_err("latent", want, &[z.c, z.t(), z.h, z.w]));
        }
        let env = &plan.resolved.env;
        let b = &plan.bufs;
        let input = env.t(&b.latent)?;
        let [_, c, h, w] = dims4(&b.first)?;
        let mut out = Clip::new(c, h, w);
        for (i, frame) in z.frames.iter().enumerate() {
            let label = format!("wan-vae-decoder chunk {i}");
            ctx.write_bytes(&input, bytemuck::cast_slice::<f32, u8>(frame.as_slice()))?;
            let mut enc = ctx.encoder(&label);
            if i == 0 {
                for cache in &b.caches {
                    let t = env.t(cache)?;
                    enc.clear_buffer(&t.buffer, t.offset, Some(t.byte_size()));
                }
            }
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&label),
                    timestamp_writes: None,
                });
                for d in &plan.resolved.lists[usize::from(i > 0)] {
                    d.record(&mut pass);
                }
            }
            ctx.submit_wait(&label, enc)?;
            let v = if i == 0 { &b.first } else { &b.later };
            let data = ctx.download(&env.t(v)?)?;
            out.frames
                .extend(data.chunks_exact(c * h * w).map(<[f32]>::to_vec));
        }
        // A NaN survives the final clamp: never hand it out as pixels.
        if let Some((f, i)) = out
            .frames
            .iter()
            .enumerate()
            .find_map(|(f, d)| d.iter().position(|v| !v.is_finite()).map(|i| (f, i)))
        {
            return Err(Error::NonFinite {
                outputs: vec!["video.frames".into()],
                samples: vec![0],
                message: format!(
                    "the VAE decoder's frame {f} holds a non-finite value at element {i} \
                     (a non-finite latent or weight)"
                ),
            });
        }
        Ok(out)
    }
}

/// Output frames of `t` latent frames: `1 + ft (t - 1)`, `ft` the product
/// of the temporal up factors (4 for Wan2.2); 0 for 0.
pub fn out_frames(cfg: &WanVaeConfig, t: usize) -> usize {
    let levels = cfg.dim_mult.len().saturating_sub(1);
    let ft: usize = (0..levels).map(|i| cfg.up_factor_t(i)).product();
    if t == 0 {
        0
    } else {
        1 + ft * (t - 1)
    }
}

/// `[T, C, H, W]` of a frame-major buffer.
fn dims4(v: &Val) -> Result<[usize; 4]> {
    match *v.shape.as_slice() {
        [t, c, h, w] => Ok([t, c, h, w]),
        _ => Err(dec_err("output", "[T, C, H, W]".into(), &v.shape)),
    }
}

/// A downloaded `[T, C, H, W]` buffer as a clip.
fn clip_of(v: &Val, data: Vec<f32>) -> Result<Clip> {
    let [_, c, h, w] = dims4(v)?;
    let mut clip = Clip::new(c, h, w);
    clip.frames = data.chunks_exact(c * h * w).map(<[f32]>::to_vec).collect();
    Ok(clip)
}
