//! The Wan2.2 VAE encoder on the device: a diffusers directory's encoder
//! weights uploaded once (f32), one recording per image size
//! ([`super::forward::record`]), run as one dispatch list.
//!
//! ```text
//! image [3, H, W] ─write─> encoder dispatches ─> quant, cond ─download─> mu, cond_latent
//! ```

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ewam_kernels::{Error, Result, Tensor};

use super::config::WanVaeConfig;
use super::forward::{record, EncBufs, MAIN};
use super::reference::Feature;
use super::weights::{build_encoder, VaeDir};
use crate::context::Context;
use crate::graph::{resolve, Graph, Layout, Resolved, Val};
use crate::model::device::{upload_all, Stored};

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

/// Plans kept per image size (least recently built dropped first).
pub const MAX_PLANS: usize = 4;

/// A plan shared between callers (a server's workers lock it per call).
pub type SharedEncPlan = Arc<Mutex<EncPlan>>;

/// The encoder on one device.
pub struct VaeEncoder {
    pub cfg: WanVaeConfig,
    tensors: HashMap<String, Tensor>,
    plans: Mutex<Vec<((usize, usize), SharedEncPlan)>>,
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
        let (tensors, _) = upload_all(ctx, "uploading VAE encoder weights", &stored, read, false)?;
        Ok(VaeEncoder {
            cfg,
            tensors,
            plans: Mutex::new(Vec::new()),
        })
    }

    /// The cached plan for `height x width` images, built on first use (at
    /// most [`MAX_PLANS`] kept).
    pub fn plan(&self, ctx: &Context, height: usize, width: usize) -> Result<SharedEncPlan> {
        let mut plans = self
            .plans
            .lock()
            .map_err(|_| Error::Internal("VAE plan cache lock poisoned".into()))?;
        if let Some((_, p)) = plans.iter().find(|(hw, _)| *hw == (height, width)) {
            return Ok(p.clone());
        }
        let plan = Arc::new(Mutex::new(self.build_plan(ctx, height, width)?));
        if plans.len() >= MAX_PLANS {
            plans.remove(0);
        }
        plans.push(((height, width), plan.clone()));
        Ok(plan)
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
        let tensors = &self.tensors;
        let mut get = |name: &str, _: &[usize]| -> Result<Val> {
            let t = tensors.get(name).ok_or_else(|| Error::Tensor {
                file: "Wan VAE device weights".into(),
                name: name.into(),
                message: "not uploaded".into(),
            })?;
            Ok(g.external(t))
        };
        let w = build_encoder(&self.cfg, &mut get)?;
        let bufs = record(&mut g, &self.cfg, &w, height, width, trace)?;
        let layout = Layout {
            lists: vec![(MAIN, vec![MAIN])],
        };
        let resolved = resolve(ctx, &g, &layout, "wan-vae-encoder")?;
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
