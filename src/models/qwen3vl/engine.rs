//! Qwen3-VL on the device: the checkpoint's weights uploaded once, one
//! resolved recording ([`VlPlan`]) per [`VlShape`], and the per-call
//! tables written on the host before each call.
//!
//! ```text
//! images + instruction ──prepare──> VlRequest { prompt ids, pixel values, grids }
//!                                    │ plan(shape).upload(tables)
//!                                    v
//!                     VlPlan dispatches ──> hidden [L, N, D] (device)
//!                       run: submit + download       front: recorded before a policy call
//! ```

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use ewam_kernels::{Dispatch, Error, Result, Tensor};

use super::config::Qwen3VlConfig;
use super::dir::VlDir;
use super::forward::{record, VlBufs, VlShape};
use super::image::{preprocess, ImageProcessorConfig};
use super::positions;
use super::prompt::{Prompt, Tokenizer};
use super::weights::{self, Checkpoint};
use crate::context::Context;
use crate::graph::{resolve, Graph, Layout, Memory, PlanCache, Resolved, Val};
use crate::images::Rgb8;
use crate::models::ewam::device::{upload_all, Stored};

/// Most tokens one greedy generation may produce.
pub const MAX_GENERATE: usize = 4096;

/// `n` as a number of tokens to generate: 1..=[`MAX_GENERATE`] (the error
/// names `--generate`, `ewam vl`'s flag and `import ewam`'s `generate`).
pub fn check_generate(n: usize) -> Result<()> {
    if n == 0 || n > MAX_GENERATE {
        return Err(Error::arg(
            "vl",
            "--generate",
            format!("{n} is outside 1..={MAX_GENERATE}"),
        ));
    }
    Ok(())
}

/// Plans kept per engine (distinct prompt lengths and image grids); beyond
/// this the least recently used plan no caller holds is dropped
/// ([`PlanCache`]).
pub const MAX_PLANS: usize = 8;

/// A plan shared between callers (each locks it for a call).
pub type SharedVlPlan = Arc<Mutex<VlPlan>>;

/// One call's host-side inputs.
#[derive(Debug, Clone)]
pub struct VlRequest {
    pub prompt: Prompt,
    /// `[Np, 3 * T * P * P]` over all images, in prompt order.
    pub pixel_values: Vec<f32>,
    pub shape: VlShape,
}

/// A call's result, read back.
#[derive(Debug, Clone)]
pub struct VlOutput {
    /// `[L, N, D]`.
    pub hidden: Vec<f32>,
    pub tokens: Vec<u32>,
    pub image_mask: Vec<u8>,
}

/// A resolved recording for one shape.
pub struct VlPlan {
    pub shape: VlShape,
    bufs: VlBufs,
    resolved: Resolved,
}

/// The model on one device.
pub struct VlEngine {
    pub cfg: Qwen3VlConfig,
    pub image: ImageProcessorConfig,
    pub tokenizer: Tokenizer,
    /// The ids greedy generation stops before ([`super::dir::eos_ids`]).
    pub eos: Vec<u32>,
    /// Device tensors by checkpoint name.
    tensors: HashMap<String, Tensor>,
    /// Device bytes of the weights.
    pub weight_bytes: u64,
    /// Keyed by shape and slot (a batch's `k`-th sample of one shape runs
    /// on slot `k`: every plan owns its activations).
    plans: PlanCache<(VlShape, usize), Mutex<VlPlan>>,
}

impl std::fmt::Debug for VlEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VlEngine")
            .field("layers", &self.cfg.text.num_hidden_layers)
            .field("hidden", &self.cfg.text.hidden_size)
            .field("weight_bytes", &self.weight_bytes)
            .finish()
    }
}

impl VlEngine {
    /// Load a checkpoint directory (SPEC section 11's `vl/`) and upload its
    /// weights to `ctx`'s device.
    pub fn open(ctx: &Context, dir: &Path, progress: bool) -> Result<VlEngine> {
        let VlDir {
            cfg,
            image,
            tokenizer,
            eos,
        } = VlDir::open(dir)?;
        let ckpt = Checkpoint::open_with(dir, cfg.clone())?;
        weights::check_schema(&cfg, &ckpt)?;
        let (tensors, weight_bytes) = upload(ctx, &ckpt, progress)?;
        Ok(VlEngine {
            cfg,
            image,
            tokenizer,
            eos,
            tensors,
            weight_bytes,
            plans: PlanCache::new("VL", MAX_PLANS),
        })
    }

    /// A device tensor by checkpoint name.
    pub fn tensor(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| Error::Tensor {
            file: "Qwen3-VL device weights".into(),
            name: name.into(),
            message: "not uploaded".into(),
        })
    }

    /// Tokenise the prompt and preprocess the images.
    pub fn prepare(&self, images: &[Rgb8], instruction: &str) -> Result<VlRequest> {
        let mut pixel_values = Vec::new();
        let mut grids = Vec::new();
        let mut image_tokens = Vec::new();
        for img in images {
            let p = preprocess(img, &self.image)?;
            let [t, h, w] = p.grid_thw;
            image_tokens.push(t * h * w / self.cfg.vision.merge_unit());
            grids.push(p.grid_thw);
            pixel_values.extend_from_slice(&p.pixel_values);
        }
        let prompt = self.tokenizer.prompt(instruction, &image_tokens)?;
        let vocab = self.cfg.text.vocab_size;
        if let Some(&id) = prompt.ids.iter().find(|&&id| id as usize >= vocab) {
            return Err(Error::arg(
                "vl prompt",
                "token ids",
                format!("token id {id} is outside the model's {vocab} embedding rows"),
            ));
        }
        let shape = VlShape {
            tokens: prompt.ids.len(),
            grids,
            generate: 0,
        };
        Ok(VlRequest {
            prompt,
            pixel_values,
            shape,
        })
    }

    /// The plan of `shape`, built on first use (at most [`MAX_PLANS`] kept,
    /// the least recently used that no caller holds dropped).
    pub fn plan(&self, ctx: &Context, shape: &VlShape) -> Result<SharedVlPlan> {
        self.plan_slot(ctx, shape, 0)
    }

    /// [`Self::plan`] of slot `slot`: a plan of its own for the `slot`-th
    /// sample of `shape` in one call.
    pub fn plan_slot(&self, ctx: &Context, shape: &VlShape, slot: usize) -> Result<SharedVlPlan> {
        let key = (shape.clone(), slot);
        self.plans
            .get_or_build(&key, || Ok(Mutex::new(self.build_plan(ctx, shape)?)))
    }

    /// Keep at least `n` plans cached ([`PlanCache::reserve`]).
    pub fn reserve_plans(&self, n: usize) {
        self.plans.reserve(n);
    }

    /// Record and resolve the forward for `shape`; a buffer past the
    /// adapter's limits is an error naming the images and the limit.
    pub fn build_plan(&self, ctx: &Context, shape: &VlShape) -> Result<VlPlan> {
        self.record_plan(ctx, shape).map_err(|e| {
            let grids: Vec<String> = shape
                .grids
                .iter()
                .map(|[_, h, w]| {
                    format!(
                        "{} x {}",
                        w * self.image.patch_size,
                        h * self.image.patch_size
                    )
                })
                .collect();
            let size = format!(
                "images resized to {} ({} VL tokens)",
                grids.join(", "),
                shape.tokens
            );
            crate::graph::limit_in_user_terms(
                e,
                ("Qwen3-VL", "image size"),
                &size,
                "send smaller images, or lower `max_pixels` (`size.longest_edge`) in \
                 preprocessor_config.json",
            )
        })
    }

    fn record_plan(&self, ctx: &Context, shape: &VlShape) -> Result<VlPlan> {
        let mut g = Graph::new();
        let tensors = &self.tensors;
        // The patch embedding's Conv3d weight `[hidden, C, T, P, P]` is the
        // GEMM weight `[hidden, C*T*P*P]`.
        let mut get = |name: &str, shape: &[usize]| -> Result<Val> {
            let t = tensors.get(name).ok_or_else(|| Error::Tensor {
                file: "Qwen3-VL device weights".into(),
                name: name.into(),
                message: "not uploaded".into(),
            })?;
            let v = g.external(t);
            match shape {
                [out, rest @ ..] if rest.len() > 1 => v.reshape(&[*out, rest.iter().product()]),
                _ => Ok(v),
            }
        };
        let w = weights::build(&self.cfg, &mut get)?;
        let bufs = record(&mut g, &self.cfg, &w, shape, &self.eos)?;
        let layout = Layout {
            lists: vec![("vl", vec!["main"])],
        };
        let resolved = resolve(ctx, &g, &layout, "qwen3-vl")?;
        Ok(VlPlan {
            shape: shape.clone(),
            bufs,
            resolved,
        })
    }

    /// Greedy generation of up to `n` tokens after the prompt (SPEC section
    /// 12), in the same submission as the prompt's forward: the hidden
    /// states and the new ids (without the prompt and the end token).
    pub fn generate(
        &self,
        ctx: &Context,
        req: &VlRequest,
        n: usize,
    ) -> Result<(VlOutput, Vec<u32>)> {
        check_generate(n)?;
        let mut req = req.clone();
        req.shape.generate = n;
        // One lock over the call and the read of its ids: the plan that ran
        // is the one read.
        let plan = self.plan(ctx, &req.shape)?;
        let plan = plan
            .lock()
            .map_err(|_| Error::Internal("VL plan lock poisoned".into()))?;
        let out = self.run_on(&plan, ctx, &req)?;
        let gen = plan
            .bufs
            .gen
            .as_ref()
            .ok_or_else(|| Error::Internal("a generation plan without its buffers".into()))?;
        let state = ctx.download_u32(&plan.resolved.env.t(&gen.state)?)?;
        let len = state[n] as usize;
        Ok((out, state[..len].to_vec()))
    }

    /// Run one call on its own submission and read the hidden states back.
    pub fn run(&self, ctx: &Context, req: &VlRequest) -> Result<VlOutput> {
        let plan = self.plan(ctx, &req.shape)?;
        let plan = plan
            .lock()
            .map_err(|_| Error::Internal("VL plan lock poisoned".into()))?;
        self.run_on(&plan, ctx, req)
    }

    /// [`Self::run`] on the locked plan of `req`'s shape.
    fn run_on(&self, plan: &VlPlan, ctx: &Context, req: &VlRequest) -> Result<VlOutput> {
        plan.upload(ctx, &self.cfg, req)?;
        ctx.run("qwen3-vl", plan.dispatches())?;
        Ok(VlOutput {
            hidden: ctx.download(&plan.hidden()?)?,
            tokens: req.prompt.ids.clone(),
            image_mask: req.prompt.image_mask.iter().map(|&m| u8::from(m)).collect(),
        })
    }
}

/// Upload every tensor the model reads (checkpoint names: the schema's,
/// untied checkpoints' `lm_head` included; a tied checkpoint's stored
/// `lm_head` and other ignored tensors are skipped), as the policy's weights are
/// ([`upload_all`]: stored dtype, or f16 under the f16 precision).
fn upload(
    ctx: &Context,
    ck: &Checkpoint,
    progress: bool,
) -> Result<(HashMap<String, Tensor>, u64)> {
    let wanted: std::collections::HashSet<String> = weights::schema(ck.config())
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    let stored: Vec<Stored<'_>> = ck
        .tensors()
        .iter()
        .filter(|t| wanted.contains(&t.name))
        .map(|t| Stored {
            name: &t.name,
            shape: &t.shape,
            dtype: t.dtype,
            bytes: t.end - t.start,
        })
        .collect();
    let read = |name: &str| ck.read_bytes(name);
    upload_all(
        ctx,
        "uploading Qwen3-VL weights",
        &stored,
        &[],
        read,
        progress,
    )
}

impl VlPlan {
    /// Write the call's inputs and tables.
    pub fn upload(&self, ctx: &Context, cfg: &Qwen3VlConfig, req: &VlRequest) -> Result<()> {
        if req.shape != self.shape {
            return Err(Error::Internal("VL request for another plan".into()));
        }
        let env = &self.resolved.env;
        let b = &self.bufs;
        let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
        let u32s = |v: &[u32]| bytemuck::cast_slice::<u32, u8>(v).to_vec();
        let grids = &req.shape.grids;
        let np = req.shape.patches();
        if req.pixel_values.len() != np * cfg.vision.patch_dim() {
            return Err(Error::shape(
                "vl request",
                "pixel_values",
                format!("[{np}, {}]", cfg.vision.patch_dim()),
                &[req.pixel_values.len()],
            ));
        }
        ctx.write_bytes(&env.t(&b.pixels)?, &f32s(&req.pixel_values))?;
        let v = &cfg.vision;
        let taps = positions::pos_embed_taps(grids, v.grid_side(), v.spatial_merge_size);
        let idx: Vec<u32> = taps.iter().flat_map(|t| t.index).collect();
        let w: Vec<f32> = taps.iter().flat_map(|t| t.weight).collect();
        ctx.write_bytes(&env.t(&b.pos_idx)?, &u32s(&idx))?;
        ctx.write_bytes(&env.t(&b.pos_w)?, &f32s(&w))?;
        let rc = positions::patch_positions(grids, v.spatial_merge_size);
        let vrope = positions::cos_sin(&positions::vision_rope_angles(
            &rc,
            v.head_dim(),
            v.rope_theta,
        ));
        ctx.write_bytes(&env.t(&b.vision_rope)?, &f32s(&vrope))?;
        let segments = positions::vision_segments(grids);
        ctx.write_bytes(&env.t(&b.vision_ranges)?, &u32s(&segment_ranges(&segments)))?;
        let ids = &req.prompt.ids;
        ctx.write_bytes(&env.t(&b.ids)?, &u32s(ids))?;
        let pos = positions::rope_index(ids, grids, cfg)?;
        let t = &cfg.text;
        let trope = positions::cos_sin(&positions::mrope_angles(
            &pos,
            t.head_dim,
            t.rope_theta,
            t.mrope_section,
        ));
        ctx.write_bytes(&env.t(&b.text_rope)?, &f32s(&trope))?;
        if let Some(gen) = &b.gen {
            // New token i sits at the prompt's largest position + 1 + i on all three axes.
            let next = pos.iter().flat_map(|p| *p).max().unwrap_or(-1) + 1;
            let gpos: Vec<[i64; 3]> = (0..req.shape.generate as i64)
                .map(|i| [next + i; 3])
                .collect();
            let grope = positions::cos_sin(&positions::mrope_angles(
                &gpos,
                t.head_dim,
                t.rope_theta,
                t.mrope_section,
            ));
            ctx.write_bytes(&env.t(&gen.rope)?, &f32s(&grope))?;
        }
        ctx.write_bytes(&env.t(&b.text_ranges)?, &u32s(&causal_ranges(ids.len())))?;
        let rows: Vec<u32> = (0..ids.len() as u32)
            .filter(|&r| req.prompt.image_mask[r as usize])
            .collect();
        let ni = np / cfg.vision.merge_unit();
        if rows.len() != ni {
            return Err(Error::arg(
                "vl request",
                "prompt",
                format!(
                    "{} <|image_pad|> tokens for {ni} merged image tokens",
                    rows.len()
                ),
            ));
        }
        if !rows.is_empty() {
            ctx.write_bytes(&env.t(&b.image_rows)?, &u32s(&rows))?;
        }
        Ok(())
    }

    /// Every launch, in order.
    pub fn dispatches(&self) -> &[Dispatch] {
        &self.resolved.lists[0]
    }

    /// The hidden states `[L, N, D]` the dispatches write.
    pub fn hidden(&self) -> Result<Tensor> {
        self.resolved.env.t(&self.bufs.hidden)
    }

    /// Device bytes by class.
    pub fn memory(&self) -> Memory {
        self.resolved.memory
    }
}

/// `(lo, hi)` key range of every vision row: its own segment (image frame).
pub fn segment_ranges(segments: &[std::ops::Range<usize>]) -> Vec<u32> {
    let mut out = Vec::new();
    for s in segments {
        for _ in s.clone() {
            out.extend([s.start as u32, s.end as u32]);
        }
    }
    out
}

/// `(0, r + 1)` for every row `r`: causal attention.
pub fn causal_ranges(n: usize) -> Vec<u32> {
    (0..n as u32).flat_map(|r| [0, r + 1]).collect()
}
