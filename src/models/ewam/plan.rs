//! A plan: the EWAM call recorded once per (config, batch, VL length, text
//! length, max steps), resolved into buffers and three dispatch lists
//! replayed by every call:
//! - `once`: time embeddings, action template, and (unless `recompute`) the
//!   VL stream, text context and isolated condition frame;
//! - `step` (N times, after copying the step's time-embedding rows, sigmas
//!   and step index into the "current" buffers): stream inputs, the blocks,
//!   the heads, then the flow update (built per RTC variant);
//! - `tail`: the phase head.

use std::collections::HashMap;
use std::sync::Arc;

use ewam_kernels::attention::Params as AttentionParams;
use ewam_kernels::flow::{flow_step_gpu, FlowStepArgs, Rtc as RtcArgs};
use ewam_kernels::{Dispatch, Dtype, Error, Result, Tensor};

use super::block::joint_mark;
use super::forward::{Bufs, Fwd, Temps};
use super::layout::{Geom, JointLayout};
use super::weights::EwamWeights;
use crate::context::Context;
use crate::graph::{resolve, AttentionTensors, Env, Graph, Layout, Memory, Val};
use crate::models::ewam::flow::{Rtc, RtcMode};
use crate::models::ewam::{Config, DeviceWeights};
use ewam_kernels::Gpu;

use super::layout::PlanShape;

/// Plan variants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PlanOptions {
    /// Recompute the VL stream, text context and (isolated) condition frame
    /// at every step instead of caching their K/V once per call (for the
    /// cache-equivalence test and the cache benchmark).
    pub recompute: bool,
    /// Also check the residual streams after every block of every step for
    /// non-finite values (extra launches in the step list; a call's error
    /// then names the first step, block and stream that went non-finite).
    pub check_activations: bool,
}

impl PlanOptions {
    /// These options, with `check_activations` also set when the
    /// environment has `EWAM_CHECK_ACTIVATIONS=1`.
    pub fn with_env(mut self) -> PlanOptions {
        self.check_activations |= std::env::var("EWAM_CHECK_ACTIVATIONS").is_ok_and(|v| v == "1");
        self
    }
}

/// The flow update's variant (its dispatch is built once per variant).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FlowVariant {
    Plain,
    Inpaint,
    /// Guided, with the bits of beta.
    Guided {
        beta_bits: u32,
    },
}

impl FlowVariant {
    pub fn of(rtc: Option<&Rtc>) -> FlowVariant {
        match rtc {
            None => FlowVariant::Plain,
            Some(r) if r.mode == RtcMode::Inpaint => FlowVariant::Inpaint,
            Some(r) => FlowVariant::Guided {
                beta_bits: (r.beta as f32).to_bits(),
            },
        }
    }
}

/// A per-step copy of one row of a per-call table into a "current" buffer.
#[derive(Debug, Clone)]
pub(crate) struct StepCopy {
    pub src: Tensor,
    /// Byte offset of the row for step 0 and bytes between steps.
    pub src_base: u64,
    pub src_step: u64,
    pub dst: Tensor,
    pub dst_off: u64,
    pub bytes: u64,
}

/// A joint-attention launch the call adjusts per block (hide mask, injection).
pub(crate) struct JointAttention {
    /// Its position in the step list.
    pub index: usize,
    pub layer: usize,
    pub spec: crate::graph::Attention,
    pub tensors: AttentionTensors,
    pub params: AttentionParams,
}

/// Everything of one policy call on the device.
pub struct Plan {
    pub cfg: Config,
    pub shape: PlanShape,
    pub options: PlanOptions,
    pub layout: JointLayout,
    pub(crate) once: Vec<Dispatch>,
    pub(crate) step: Vec<Dispatch>,
    pub(crate) tail: Vec<Dispatch>,
    pub(crate) step_copies: Vec<StepCopy>,
    pub(crate) joint: Vec<JointAttention>,
    /// The plan's buffers (symbolic) and their tensors.
    pub(crate) bufs: Bufs,
    pub(crate) temps: Temps,
    pub(crate) env: Env,
    flow: HashMap<FlowVariant, Arc<Dispatch>>,
    /// Device bytes by lifetime class.
    pub memory: Memory,
}

impl std::fmt::Debug for Plan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plan")
            .field("shape", &self.shape)
            .field("once", &self.once.len())
            .field("step", &self.step.len())
            .finish()
    }
}

fn check_shape(cfg: &Config, shape: &PlanShape) -> Result<()> {
    if shape.batch == 0 || shape.vl_tokens == 0 || shape.max_steps == 0 {
        return Err(Error::arg(
            "plan",
            "shape",
            format!("{shape:?}: batch, vl_tokens and max_steps must be > 0"),
        ));
    }
    if cfg.video.cross_attn != (shape.text_len > 0) {
        return Err(Error::arg(
            "plan",
            "text_len",
            format!(
                "{} with cross_attn = {}",
                shape.text_len, cfg.video.cross_attn
            ),
        ));
    }
    // Every buffer size below is a product of these: bound them first.
    let bounded = crate::models::ewam::bounds::Shape {
        batch: ("batch", shape.batch),
        vl_tokens: ("vl_tokens", shape.vl_tokens),
        text_len: ("text_len", shape.text_len),
        steps: ("max_steps", shape.max_steps),
    };
    crate::models::ewam::bounds::check_shape(cfg, "plan", &bounded)
}

impl Plan {
    /// Record the call, resolve it (buffers placed by liveness, every
    /// dispatch built once).
    pub fn new(
        ctx: &Context,
        w: &DeviceWeights,
        shape: PlanShape,
        options: PlanOptions,
    ) -> Result<Plan> {
        let cfg = w.config.clone();
        check_shape(&cfg, &shape)?;
        let layout = JointLayout::new(Geom::new(&cfg, &shape));
        let mut g = Graph::new();
        let weights = EwamWeights::register(&mut g, w)?;
        let bufs = Bufs::declare(&mut g, &cfg, &shape, &layout)?;
        // On the matrix units (f16 precision, no kernel forced by the
        // environment) the skinny rows' LayerNorms run inside their GEMMs
        // and the activations only GEMMs read are stored as f16.
        let env = |v| ewam_kernels::gpu::env_override(v).is_none();
        let matrix_units = ctx.precision() == ewam_kernels::Precision::F16 && env("EWAM_GEMM");
        let f16_act = matrix_units
            && env("EWAM_ATTENTION")
            && ewam_kernels::attention::coop_heuristic(ctx, cfg.head_dim, false).is_some();
        let act = if f16_act { Dtype::F16 } else { Dtype::F32 };
        let temps = Temps::declare(&mut g, &cfg, &layout, act);
        let fwd = Fwd {
            telemetry_per_step: cfg.layers * layout.telemetry_tiles() * cfg.heads * 5,
            heads: cfg.heads,
            head_dim: cfg.head_dim,
            eps: cfg.eps as f32,
            check_activations: options.check_activations,
            fuse_ln: matrix_units,
            cfg,
            layout,
            w: weights,
            b: bufs,
            t: temps,
        };
        let joint_specs = fwd.record(&mut g)?;
        let cached = ["vl", "text", "condition"];
        let (once, step): (Vec<&str>, Vec<&str>) = if options.recompute {
            (vec!["time", "template"], [&cached[..], &["step"]].concat())
        } else {
            (
                [&["time", "template"][..], &cached[..]].concat(),
                vec!["step"],
            )
        };
        let lists = Layout {
            lists: vec![("once", once), ("step", step), ("tail", vec!["tail"])],
        };
        let mut r = resolve(ctx, &g, &lists, "plan")?;
        let joint = joint_specs
            .into_iter()
            .enumerate()
            .map(|(layer, spec)| {
                let placed = r.mark(&joint_mark(layer))?;
                let tensors = spec.tensors(&r.env)?;
                let params = ewam_kernels::attention::attention_params(ctx, &spec.args(&tensors))?;
                Ok(JointAttention {
                    index: placed.first,
                    layer,
                    spec,
                    tensors,
                    params,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let tail = std::mem::take(&mut r.lists[2]);
        let step_list = std::mem::take(&mut r.lists[1]);
        let once_list = std::mem::take(&mut r.lists[0]);
        let Fwd {
            cfg, layout, b, t, ..
        } = fwd;
        let mut plan = Plan {
            cfg,
            shape,
            options,
            layout,
            once: once_list,
            step: step_list,
            tail,
            step_copies: Vec::new(),
            joint,
            bufs: b,
            temps: t,
            env: r.env,
            flow: HashMap::new(),
            memory: r.memory,
        };
        plan.step_copies = plan.step_copies()?;
        Ok(plan)
    }

    /// The tensor of one of the plan's buffers.
    pub(crate) fn t(&self, v: &Val) -> Result<Tensor> {
        self.env.t(v)
    }

    /// Per-step copies of the step's rows (timestep row 1 + j) into the
    /// current tables, and of its sigmas and index.
    fn step_copies(&self) -> Result<Vec<StepCopy>> {
        let mut out = Vec::new();
        for tb in [&self.bufs.time_video, &self.bufs.time_action] {
            let (e_row, e0_row) = ((tb.dim * 4) as u64, (6 * tb.dim * 4) as u64);
            for (src, dst, row) in [(&tb.e, &tb.cur_e, e_row), (&tb.e0, &tb.cur_e0, e0_row)] {
                let (src, dst) = (self.t(src)?, self.t(dst)?);
                // Row 0 (t = 0) is the same every step; copying it per step
                // keeps the recording uniform and costs one row.
                out.push(StepCopy {
                    src: src.clone(),
                    src_base: 0,
                    src_step: 0,
                    dst: dst.clone(),
                    dst_off: 0,
                    bytes: row,
                });
                out.push(StepCopy {
                    src,
                    src_base: row,
                    src_step: row,
                    dst,
                    dst_off: row,
                    bytes: row,
                });
            }
        }
        let b = &self.bufs;
        out.push(StepCopy {
            src: self.t(&b.sigmas_all)?,
            src_base: 0,
            src_step: 16,
            dst: self.t(&b.cur_sigmas)?,
            dst_off: 0,
            bytes: 16,
        });
        out.push(StepCopy {
            src: self.t(&b.steps_all)?,
            src_base: 0,
            src_step: 4,
            dst: self.t(&b.cur_step)?,
            dst_off: 0,
            bytes: 4,
        });
        Ok(out)
    }

    /// The flow-step dispatch for an RTC variant (built once per variant).
    pub(crate) fn flow_dispatch(
        &mut self,
        ctx: &Context,
        rtc: Option<&Rtc>,
    ) -> Result<Arc<Dispatch>> {
        let key = FlowVariant::of(rtc);
        if let Some(d) = self.flow.get(&key) {
            return Ok(d.clone());
        }
        let b = &self.bufs;
        let (delay, prefix, weights) = (
            self.t(&b.rtc_delay)?,
            self.t(&b.rtc_prefix)?,
            self.t(&b.rtc_weights)?,
        );
        let rtc_args = match key {
            FlowVariant::Plain => RtcArgs::None,
            FlowVariant::Inpaint => RtcArgs::Inpaint {
                delay: &delay,
                prefix: &prefix,
            },
            FlowVariant::Guided { beta_bits } => RtcArgs::Guided {
                weights: &weights,
                prefix: &prefix,
                beta: f32::from_bits(beta_bits),
            },
        };
        let (xv, vv, xa, va, sig) = (
            self.t(&b.x_video)?,
            self.t(&b.v_video)?,
            self.t(&b.x_action)?,
            self.t(&b.v_action)?,
            self.t(&b.cur_sigmas)?,
        );
        let d = Arc::new(flow_step_gpu(
            ctx,
            &FlowStepArgs {
                label: "flow",
                x_video: &xv,
                v_video: &vv,
                x_action: &xa,
                v_action: &va,
                batch: self.shape.batch,
                chunk: self.cfg.action.chunk,
                action_dim: self.cfg.action.action_dim,
                sigmas: &sig,
                rtc: rtc_args,
            },
        )?);
        self.flow.insert(key, d.clone());
        Ok(d)
    }

    /// Dispatches per call (once), per step (blocks, heads, flow) and in the tail.
    pub fn dispatch_counts(&self) -> (usize, usize, usize) {
        (self.once.len(), self.step.len() + 1, self.tail.len())
    }

    /// The once and step dispatch lists.
    pub fn dispatch_lists(&self) -> (&[Dispatch], &[Dispatch]) {
        (&self.once, &self.step)
    }

    pub fn geom(&self) -> Geom {
        self.layout.g
    }

    /// Telemetry tiles per (step, layer).
    pub fn telemetry_tiles(&self) -> usize {
        self.layout.telemetry_tiles()
    }

    /// Device bytes of the plan: temporaries, persistent buffers, caches.
    pub fn device_bytes(&self) -> u64 {
        self.memory.temporaries + self.memory.persistent + self.memory.caches
    }
}
