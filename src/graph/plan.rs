//! A plan: every buffer and dispatch of a policy call, built once per
//! (config, batch, VL length, text length, max steps).
//!
//! The call is three dispatch lists recorded into one command buffer:
//! - `once`: time embeddings of every step's timestep (rows = timestep slots
//!   `[t = 0, t_0, .., t_{N-1}]`), the VL stream through all blocks (its K/V
//!   cached per layer), the text context K/V (`cross_attn`), and in
//!   `isolated` mode the condition frame through all blocks (its K/V cached:
//!   it never sees noisy tokens, so this is exact);
//! - `step` (replayed N times, after copying the step's time-embedding rows,
//!   sigmas and step index into the "current" buffers): the video rows
//!   (future, plus condition in `full` mode) and the action rows of every
//!   block with one joint attention per block, the two heads and the flow
//!   update of both latents;
//! - `tail`: the phase head on the last step's action stream.
//!
//! Per-token timesteps become per-row *slots*: slot 0 is t = 0 (condition
//! tokens, RTC-inpainted chunk tokens), slot 1 the step's timestep; every
//! modulation reads `block.modulation + e0[slot[row]]`.
//!
//! Temporaries live in an [`Arena`] placed by liveness; persistent state
//! (residual streams, latents, caches, tables) has its own buffers.

use std::collections::HashMap;

use ewam_kernels::attention::{
    self, AttentionArgs, Stream, TelemetryOut, TileList, Visibility, BK, BQ, KT, QT,
};
use ewam_kernels::elementwise::{
    axpby_gpu, copy_rows_gpu, silu_gpu, AxpbyArgs, CopyRowsArgs, SiluArgs,
};
use ewam_kernels::embed::{freq_pieces, timestep_embedding_gpu, TimestepEmbeddingArgs};
use ewam_kernels::flow::{flow_step_gpu, FlowStepArgs, Rtc as RtcArgs};
use ewam_kernels::gemm::{gemm_gpu, Activation, Gate, GemmArgs, Output, RowMap};
use ewam_kernels::norm::{
    layernorm_affine_gpu, layernorm_mod_gpu, rmsnorm_gpu, Modulation, NormArgs,
};
use ewam_kernels::patch::{
    patchify_gpu, unpatchify_gpu, PatchGeometry, PatchifyArgs, UnpatchifyArgs,
};
use ewam_kernels::reduce::{mean_rows_gpu, MeanRowsArgs};
use ewam_kernels::rope::{qk_norm_rope_gpu, rope1d_table, rope3d_table, QkNormRopeArgs, Rope};
use ewam_kernels::{Dispatch, Dtype, Error, Result, Tensor};

use super::arena::{Arena, ArenaBuilder, Live, Temp};
use crate::context::Context;
use crate::model::{ActionRope, ConditionAttention, Config, DeviceWeights, VlRope};

/// What a plan is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PlanShape {
    pub batch: usize,
    /// Rows per sample of `vl.hidden` (the longest VL sequence).
    pub vl_tokens: usize,
    /// Rows per sample of `text.context` (0 without cross-attention).
    pub text_len: usize,
    /// Most flow steps a call may ask for.
    pub max_steps: usize,
}

/// Plan variants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PlanOptions {
    /// Recompute the VL stream, text context and (isolated) condition frame
    /// at every step instead of caching their K/V once per call (for the
    /// cache-equivalence test and the cache benchmark).
    pub recompute: bool,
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

/// Tile lists of one attention family, sized for the worst case.
#[derive(Debug)]
pub(crate) struct TileBuf {
    pub qt: Tensor,
    pub kt: Tensor,
    pub q_cap: usize,
    pub k_cap: usize,
}

/// Per-stream time-embedding buffers: rows are timestep slots.
#[derive(Debug)]
pub(crate) struct TimeBufs {
    /// `[slots, 3]` time pieces, written per call.
    pub times: Tensor,
    /// `e [slots, dim]` and `e0 [slots, 6 dim]` for all slots.
    pub e: Tensor,
    pub e0: Tensor,
    /// The two rows the blocks read: slot 0 (t = 0), slot 1 (this step).
    pub cur_e: Tensor,
    pub cur_e0: Tensor,
    pub dim: usize,
}

/// Buffers the host writes per call or reads back.
#[derive(Debug)]
pub struct CallBuffers {
    /// `[source_layers, B, N, vl.dim]` (sample-major input transposed so a
    /// layer's rows are contiguous).
    pub vl_hidden: Tensor,
    pub cond_latent: Tensor,
    /// `[B, state_dim]`
    pub state: Tensor,
    /// `[B, Lt, text_dim]`
    pub text: Option<Tensor>,
    /// Flow state: `[B, C, Ff, H, W]` and `[B, chunk, action_dim]`.
    pub x_video: Tensor,
    pub x_action: Tensor,
    /// RTC prefix `[B, chunk, action_dim]`, delay u32 `[B]`, soft mask `[B, chunk]`.
    pub rtc_prefix: Tensor,
    pub rtc_delay: Tensor,
    pub rtc_weights: Tensor,
    /// Per-row slots: video rows (per step), action rows, chunk rows.
    pub slots_video: Tensor,
    pub slots_action: Tensor,
    pub slots_chunk: Tensor,
    /// Per-call tables: sigmas `[max_steps, 4]`, step index `[max_steps]`.
    pub sigmas_all: Tensor,
    pub steps_all: Tensor,
    pub cur_sigmas: Tensor,
    pub cur_step: Tensor,
    /// `[B]`
    pub phase: Tensor,
    /// `[max_steps, layers, tel_tiles, heads, 5]`
    pub telemetry: Tensor,
}

/// An attention dispatch whose hide mask the call sets per block.
#[derive(Debug)]
pub(crate) struct JointAttention {
    pub index: usize,
    pub layer: usize,
    pub params: attention::Params,
    /// Slots 0-3 as bound (fresh video and action q/k/v, condition and VL
    /// caches of this layer), to rebind with injected K/V in slot 4.
    pub slots: [Option<Tensor>; 4],
    pub tel_base: usize,
}

/// Tensors K/V capture copies from.
#[derive(Debug)]
pub(crate) struct CaptureSources {
    /// Fresh fused q/k/v rows of the video and action streams (one block's).
    pub qkv_video: Tensor,
    pub qkv_action: Tensor,
    /// Per-layer caches (empty when the mode has none).
    pub cond_cache: Vec<Tensor>,
    pub vl_cache: Vec<Tensor>,
    pub attn_out: Tensor,
    pub tel_per_step: usize,
}

/// Everything of one policy call on the device.
pub struct Plan {
    pub cfg: Config,
    pub shape: PlanShape,
    pub options: PlanOptions,
    pub(crate) once: Vec<Dispatch>,
    pub(crate) step: Vec<Dispatch>,
    pub(crate) tail: Vec<Dispatch>,
    pub(crate) step_copies: Vec<StepCopy>,
    pub(crate) joint: Vec<JointAttention>,
    pub(crate) tiles_joint: TileBuf,
    pub(crate) tiles_vl: TileBuf,
    pub(crate) tiles_cond: Option<TileBuf>,
    pub(crate) tiles_cross: Option<TileBuf>,
    pub(crate) tiles_cross_cond: Option<TileBuf>,
    /// Telemetry tiles per (step, layer): `B * ceil(Ta / BQ)`.
    pub tel_tiles: usize,
    pub(crate) time_v: TimeBufs,
    pub(crate) time_a: TimeBufs,
    pub bufs: CallBuffers,
    /// Flow-step dispatches by RTC variant (built on first use).
    pub(crate) flow: std::sync::Mutex<HashMap<FlowKey, std::sync::Arc<Dispatch>>>,
    /// Velocities the flow step reads.
    pub(crate) v_video: Tensor,
    pub(crate) v_action: Tensor,
    pub arena: Arena,
    pub(crate) slot_len: SlotLens,
    pub(crate) capture_src: CaptureSources,
    /// Device bytes: K/V caches, persistent activations and tables.
    pub cache_bytes: u64,
    pub persistent_bytes: u64,
}

/// Element counts of the tensors bound to each attention family's slots
/// (what the tile lists are validated against).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SlotLens {
    pub joint: [usize; 5],
    pub vl: [usize; 5],
    pub cond: [usize; 5],
    pub cross_q: usize,
    pub cross_k: usize,
}

impl SlotLens {
    pub fn cross(&self, _rows: usize) -> [usize; 5] {
        [self.cross_q, self.cross_k, 0, 0, 0]
    }
}

/// The flow variant: 0 none, 1 inpaint, 2 guided (with beta's bits).
pub(crate) type FlowKey = (u8, u32);

impl std::fmt::Debug for Plan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plan")
            .field("shape", &self.shape)
            .field("once", &self.once.len())
            .field("step", &self.step.len())
            .finish()
    }
}

/// Geometry shared by the builder and the call.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geom {
    pub b: usize,
    pub n: usize,
    pub lt: usize,
    pub hd: usize,
    pub tc: usize,
    pub tf: usize,
    /// Video rows per sample run every step: tf (isolated) or tc + tf (full).
    pub tv: usize,
    /// First future row within a sample's per-step video rows.
    pub f0: usize,
    pub ta: usize,
    pub chunk: usize,
    pub full: bool,
    pub slots: usize,
}

impl Geom {
    pub fn new(cfg: &Config, s: &PlanShape) -> Geom {
        let full = cfg.video.condition_attention == ConditionAttention::Full;
        let (tc, tf) = (cfg.cond_tokens(), cfg.future_tokens());
        Geom {
            b: s.batch,
            n: s.vl_tokens,
            lt: s.text_len,
            hd: cfg.hd(),
            tc,
            tf,
            tv: if full { tc + tf } else { tf },
            f0: if full { tc } else { 0 },
            ta: cfg.action_tokens(),
            chunk: cfg.action.chunk,
            full,
            slots: 1 + s.max_steps,
        }
    }
}

/// Collects dispatches while the plan is built.
struct Ops<'a> {
    ctx: &'a Context,
    list: Vec<Dispatch>,
}

impl<'a> Ops<'a> {
    fn push(&mut self, d: Result<Dispatch>) -> Result<usize> {
        self.list.push(d?);
        Ok(self.list.len() - 1)
    }
    /// `y = act(x W^T + b)` with `{name}.weight [N, K]` and `{name}.bias`,
    /// dense rows: the common case of [`Ops::gemm`].
    fn linear(
        &mut self,
        w: &DeviceWeights,
        name: &str,
        x: &Tensor,
        y: &Tensor,
        m: usize,
        act: Activation,
    ) -> Result<()> {
        let wt = w.get(&format!("{name}.weight"))?;
        let (n, k) = (wt.dim_from_end(1), wt.dim_from_end(0));
        let b = w.get(&format!("{name}.bias"))?;
        self.gemm(
            name,
            x,
            RowMap::dense(k),
            wt,
            Some(b),
            y,
            RowMap::dense(n),
            m,
            act,
            Output::Store,
            None,
        )
    }

    /// `y = x W^T (+ b)` with `{name}.weight [N, K]` and, when the model has
    /// it, `{name}.bias`; dense x rows, y rows through `y_rows`.
    fn linear_rows(
        &mut self,
        w: &DeviceWeights,
        name: &str,
        x: &Tensor,
        y: &Tensor,
        y_rows: RowMap,
        m: usize,
    ) -> Result<()> {
        let wt = w.get(&format!("{name}.weight"))?;
        let k = wt.dim_from_end(0);
        let b = w.opt(&format!("{name}.bias"));
        self.gemm(
            name,
            x,
            RowMap::dense(k),
            wt,
            b,
            y,
            y_rows,
            m,
            Activation::None,
            Output::Store,
            None,
        )
    }

    fn extend(&mut self, d: Result<Vec<Dispatch>>) -> Result<()> {
        self.list.extend(d?);
        Ok(())
    }
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        &mut self,
        label: &str,
        x: &Tensor,
        x_rows: RowMap,
        w: &Tensor,
        bias: Option<&Tensor>,
        y: &Tensor,
        y_rows: RowMap,
        m: usize,
        act: Activation,
        out: Output,
        gate: Option<Gate<'_>>,
    ) -> Result<()> {
        let mut a = GemmArgs::new(label, x, w, y, m);
        a.x_rows = x_rows;
        a.y_rows = y_rows;
        a.bias = bias;
        a.act = act;
        a.out = out;
        a.gate = gate;
        let d = gemm_gpu(self.ctx, &a);
        self.extend(d)
    }
}

/// A `[rows, ld]` view starting at column `col` of a row-major tensor (for
/// writing Q, K, V into one fused buffer).
fn cols(t: &Tensor, col: usize) -> Result<Tensor> {
    let n = t.numel();
    t.slice(col, &[n - col], &t.name)
}

/// Where a block writes its projections.
struct QkvOut<'a> {
    q: &'a Tensor,
    q_rows: RowMap,
    k: &'a Tensor,
    v: &'a Tensor,
    kv_rows: RowMap,
}

impl Plan {
    /// Build the plan: allocate every buffer and create every dispatch.
    ///
    /// Built twice: first with every temporary in its own buffer, to read
    /// from the buffers each dispatch binds the op interval in which each
    /// temporary is live (ops in call order: once, step, tail); then for
    /// real, with temporaries sharing buffers by those intervals.
    pub fn new(
        ctx: &Context,
        w: &DeviceWeights,
        shape: PlanShape,
        options: PlanOptions,
    ) -> Result<Plan> {
        let probe = Plan::build(ctx, w, shape, options, None)?;
        let live = probe.liveness();
        drop(probe);
        Plan::build(ctx, w, shape, options, Some(&live))
    }

    /// The live interval of every temporary over the call's op sequence.
    fn liveness(&self) -> Vec<Live> {
        let ops: Vec<&Dispatch> = self
            .once
            .iter()
            .chain(&self.step)
            .chain(&self.tail)
            .collect();
        self.arena
            .tensors()
            .iter()
            .map(|t| {
                let uses = |(i, d): (usize, &&Dispatch)| {
                    d.buffers.iter().any(|b| *b == *t.buffer).then_some(i)
                };
                let first = ops.iter().enumerate().find_map(uses)?;
                let last = ops.iter().enumerate().rev().find_map(uses)?;
                Some((first, last))
            })
            .collect()
    }

    fn build(
        ctx: &Context,
        w: &DeviceWeights,
        shape: PlanShape,
        options: PlanOptions,
        live: Option<&[Live]>,
    ) -> Result<Plan> {
        let cfg = w.config.clone();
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
        let g = Geom::new(&cfg, &shape);
        let (b, n, hd) = (g.b, g.n, g.hd);
        let (dv, da, dvl) = (cfg.video.dim, cfg.action.dim, cfg.vl.dim);
        let eps = cfg.eps as f32;
        let layers = cfg.layers;
        let f32_ = Dtype::F32;

        // ---- persistent buffers -------------------------------------------------
        let mut persistent = 0u64;
        let mut alloc = |name: &str, shape: &[usize], dt: Dtype| -> Result<Tensor> {
            let t = ctx.zeros(name, shape, dt)?;
            persistent += t.byte_size();
            Ok(t)
        };
        let c = cfg.video.latent_channels;
        let (hh, ww) = (cfg.video.latent_height, cfg.video.latent_width);
        let cpp = cfg.patch_features();
        let adim = cfg.action.action_dim;
        let bufs = CallBuffers {
            vl_hidden: alloc("vl.hidden", &[cfg.vl.source_layers, b, n, dvl], f32_)?,
            cond_latent: alloc(
                "video.cond_latent",
                &[b, c, cfg.video.cond_frames, hh, ww],
                f32_,
            )?,
            state: alloc("action.state", &[b, cfg.action.state_dim], f32_)?,
            text: if g.lt > 0 {
                Some(alloc("text.context", &[b, g.lt, cfg.video.text_dim], f32_)?)
            } else {
                None
            },
            x_video: alloc("x_video", &[b, c, cfg.video.future_frames, hh, ww], f32_)?,
            x_action: alloc("x_action", &[b, g.chunk, adim], f32_)?,
            rtc_prefix: alloc("rtc.prefix", &[b, g.chunk, adim], f32_)?,
            rtc_delay: alloc("rtc.delay", &[b], Dtype::U32)?,
            rtc_weights: alloc("rtc.weights", &[b, g.chunk], f32_)?,
            slots_video: alloc("slots.video", &[b * g.tv], Dtype::U32)?,
            slots_action: alloc("slots.action", &[b * g.ta], Dtype::U32)?,
            slots_chunk: alloc("slots.chunk", &[b * g.chunk], Dtype::U32)?,
            sigmas_all: alloc("sigmas", &[shape.max_steps, 4], f32_)?,
            steps_all: alloc("steps", &[shape.max_steps], Dtype::U32)?,
            cur_sigmas: alloc("sigmas.current", &[4], f32_)?,
            cur_step: alloc("step.current", &[1], Dtype::U32)?,
            phase: alloc("phase", &[b], f32_)?,
            telemetry: alloc("telemetry", &[1], f32_)?, // resized below
        };
        let tel_tiles = b * g.ta.div_ceil(BQ);
        let tel_per_step = layers * tel_tiles * cfg.heads * 5;
        let telemetry = alloc("telemetry", &[shape.max_steps * tel_per_step], f32_)?;
        let bufs = CallBuffers { telemetry, ..bufs };
        // Residual streams.
        let xv = alloc("x.video", &[b * g.tv, dv], f32_)?;
        let xa = alloc("x.action", &[b * g.ta, da], f32_)?;
        let xa_template = alloc("x.action.template", &[b * g.ta, da], f32_)?;
        let xc0 = alloc("x.cond.embedded", &[b * g.tc, dv], f32_)?;
        let zvl = alloc("z.vl", &[b * n, dvl], f32_)?;
        let v_video = alloc("v.video", &[b, c, cfg.video.future_frames, hh, ww], f32_)?;
        let v_action = alloc("v.action", &[b, g.chunk, adim], f32_)?;
        let slots_zero = alloc("slots.zero", &[b * g.tc.max(g.lt).max(1)], Dtype::U32)?;
        let slots_future = ctx.upload_u32("slots.future", &[b * g.tf], &vec![1; b * g.tf])?;
        persistent += slots_future.byte_size();
        // Time embeddings.
        let time = |name: &str, dim: usize, freq: usize| -> Result<(TimeBufs, Tensor)> {
            let t = TimeBufs {
                times: ctx.zeros(&format!("{name}.times"), &[g.slots, 3], f32_)?,
                e: ctx.zeros(&format!("{name}.e"), &[g.slots, dim], f32_)?,
                e0: ctx.zeros(&format!("{name}.e0"), &[g.slots, 6 * dim], f32_)?,
                cur_e: ctx.zeros(&format!("{name}.e.current"), &[2, dim], f32_)?,
                cur_e0: ctx.zeros(&format!("{name}.e0.current"), &[2, 6 * dim], f32_)?,
                dim,
            };
            let freqs =
                ctx.upload_f32(&format!("{name}.freqs"), &[freq / 2, 3], &freq_pieces(freq))?;
            Ok((t, freqs))
        };
        let (time_v, freqs_v) = time("video.time", dv, cfg.video.freq_dim)?;
        let (time_a, freqs_a) = time("action.time", da, cfg.action.freq_dim)?;
        // Rope tables (angles in f64 on the host).
        let gh = cfg.video.latent_height / cfg.video.patch[1];
        let gw = cfg.video.latent_width / cfg.video.patch[2];
        let frames = cfg.cond_token_frames() + cfg.future_token_frames();
        let rope_v = ctx.upload_f32(
            "rope3d",
            &[g.tc + g.tf, cfg.head_dim / 2, 2],
            &rope3d_table(frames, gh, gw, cfg.head_dim, cfg.rope_theta),
        )?;
        let rope_a = ctx.upload_f32(
            "rope1d.action",
            &[g.ta, cfg.head_dim / 2, 2],
            &rope1d_table(g.ta, cfg.head_dim, cfg.rope_theta),
        )?;
        let rope_vl = ctx.upload_f32(
            "rope1d.vl",
            &[n, cfg.head_dim / 2, 2],
            &rope1d_table(n, cfg.head_dim, cfg.rope_theta),
        )?;
        // K/V caches, one slice per layer: [layers, rows, 2 HD] (K then V).
        let mut cache_bytes = 0u64;
        let mut cache = |name: &str, rows: usize| -> Result<Vec<Tensor>> {
            let all = ctx.zeros(name, &[layers, rows, 2 * hd], f32_)?;
            cache_bytes += all.byte_size();
            (0..layers)
                .map(|l| all.slice(l * rows * 2 * hd, &[rows, 2 * hd], &format!("{name}[{l}]")))
                .collect()
        };
        let vl_cache = cache("cache.vl", b * n)?;
        let cond_cache = if g.full {
            Vec::new()
        } else {
            cache("cache.condition", b * g.tc)?
        };
        let ctx_cache = if g.lt > 0 {
            cache("cache.text", b * g.lt)?
        } else {
            Vec::new()
        };

        // ---- temporaries ------------------------------------------------------------
        // Op phases for liveness: 0..9 within a block; the VL, condition and
        // step passes reuse the same intervals (they never overlap in time).
        let mut ab = ArenaBuilder::new();
        let rows_v = b * g.tv;
        let rows_a = b * g.ta;
        let big_v = rows_v.max(b * g.tc);
        let h_v = ab.declare("h.video", &[big_v, dv], f32_);
        let h_a = ab.declare("h.action", &[rows_a, da], f32_);
        let qkv_v = ab.declare("qkv.video", &[rows_v, 3 * hd], f32_);
        let qkv_a = ab.declare("qkv.action", &[rows_a, 3 * hd], f32_);
        let q_c = ab.declare("q.condition", &[b * g.tc, hd], f32_);
        let attn_o = ab.declare("attn.out", &[rows_v.max(b * g.tc) + rows_a, hd], f32_);
        let ffn_v = ab.declare("ffn.video", &[big_v, cfg.video.ffn_dim], f32_);
        let ffn_a = ab.declare("ffn.action", &[rows_a, cfg.action.ffn_dim], f32_);
        let cross_q = ab.declare("cross.q", &[big_v, hd], f32_);
        let cross_o = ab.declare("cross.out", &[big_v, hd], f32_);
        let h_vl = ab.declare("h.vl", &[b * n, dvl], f32_);
        let q_vl = ab.declare("q.vl", &[b * n, hd], f32_);
        let o_vl = ab.declare("attn.vl", &[b * n, hd], f32_);
        let tok = ab.declare("tokens", &[b * g.tf.max(g.tc), cpp], f32_);
        let vhead = ab.declare("head.video", &[b * g.tf, cpp], f32_);
        let t_emb = ab.declare(
            "time.emb",
            &[g.slots, cfg.video.freq_dim.max(cfg.action.freq_dim)],
            f32_,
        );
        let t_hid = ab.declare("time.hidden", &[g.slots, dv.max(da)], f32_);
        let t_silu = ab.declare("time.silu", &[g.slots, dv.max(da)], f32_);
        let ctx_hid = ab.declare("text.hidden", &[b * g.lt.max(1), dv], f32_);
        let ctx_emb = ab.declare("text.embedded", &[b * g.lt.max(1), dv], f32_);
        let phase_mean = ab.declare("phase.mean", &[b, da], f32_);
        let phd = cfg.action.phase_head_dim.max(1);
        let phase_hid = ab.declare("phase.hidden", &[b, phd], f32_);
        let arena = ab.build(ctx, "plan", live)?;
        let t = |x: Temp| arena.get(x).clone();
        let (h_v, h_a, qkv_v, qkv_a, q_c, attn_o) =
            (t(h_v), t(h_a), t(qkv_v), t(qkv_a), t(q_c), t(attn_o));
        let (ffn_v, ffn_a, cross_q, cross_o) = (t(ffn_v), t(ffn_a), t(cross_q), t(cross_o));
        let (h_vl, q_vl, o_vl, tok, vhead) = (t(h_vl), t(q_vl), t(o_vl), t(tok), t(vhead));
        let (t_emb, t_hid, t_silu, ctx_hid, ctx_emb) =
            (t(t_emb), t(t_hid), t(t_silu), t(ctx_hid), t(ctx_emb));
        let (phase_mean, phase_hid) = (t(phase_mean), t(phase_hid));

        // ---- tile lists ----------------------------------------------------------
        let tilebuf = |name: &str, q_cap: usize, k_cap: usize| -> Result<TileBuf> {
            Ok(TileBuf {
                qt: ctx.zeros(&format!("{name}.qtiles"), &[q_cap.max(1) * QT], Dtype::U32)?,
                kt: ctx.zeros(&format!("{name}.ktiles"), &[k_cap.max(1) * KT], Dtype::U32)?,
                q_cap,
                k_cap,
            })
        };
        let tiles_of = |rows: usize| rows.div_ceil(BQ);
        let ktiles_of = |rows: usize| rows.div_ceil(BK);
        // Joint (per step): per sample, query segments video rows + action rows
        // (+ condition rows in full mode), each listing its key tiles; VL keys may
        // split into up to N runs.
        let joint_q =
            b * (tiles_of(g.tf) + tiles_of(g.ta) + if g.full { tiles_of(g.tc) } else { 0 });
        let joint_k_per_seg = ktiles_of(g.tc) + ktiles_of(g.tf) + ktiles_of(g.ta) + n;
        let tiles_joint = tilebuf("joint", joint_q, b * 3 * joint_k_per_seg)?;
        let tiles_vl = tilebuf("vl", b * tiles_of(n), b * n)?;
        let tiles_cond = if g.full {
            None
        } else {
            Some(tilebuf("cond", b * tiles_of(g.tc), b * ktiles_of(g.tc))?)
        };
        let tiles_cross = if g.lt > 0 {
            Some(tilebuf("cross", b * tiles_of(g.tv), b * ktiles_of(g.lt))?)
        } else {
            None
        };
        let tiles_cross_cond = if g.lt > 0 && !g.full {
            Some(tilebuf(
                "cross.cond",
                b * tiles_of(g.tc),
                b * ktiles_of(g.lt),
            )?)
        } else {
            None
        };

        let mut once = Ops {
            ctx,
            list: Vec::new(),
        };
        let mut step = Ops {
            ctx,
            list: Vec::new(),
        };
        let mut tail = Ops {
            ctx,
            list: Vec::new(),
        };

        // ---- once: time embeddings of all slots --------------------------------------
        for (name, tb, freqs, freq_dim, dim) in [
            ("video", &time_v, &freqs_v, cfg.video.freq_dim, dv),
            ("action", &time_a, &freqs_a, cfg.action.freq_dim, da),
        ] {
            let p = format!("{name}.");
            let emb = t_emb.slice(0, &[g.slots, freq_dim], "time.emb")?;
            let hid = t_hid.slice(0, &[g.slots, dim], "time.hidden")?;
            let sil = t_silu.slice(0, &[g.slots, dim], "time.silu")?;
            once.push(timestep_embedding_gpu(
                ctx,
                &TimestepEmbeddingArgs {
                    label: name,
                    times: &tb.times,
                    freqs,
                    out: &emb,
                    m: g.slots,
                    freq_dim,
                },
            ))?;
            // e = Linear2(SiLU(Linear1(emb)))
            once.linear(
                w,
                &format!("{p}time_embedding.0"),
                &emb,
                &hid,
                g.slots,
                Activation::Silu,
            )?;
            once.linear(
                w,
                &format!("{p}time_embedding.2"),
                &hid,
                &tb.e,
                g.slots,
                Activation::None,
            )?;
            // e0 = Linear3(SiLU(e))  [slots, 6 dim]
            once.push(silu_gpu(
                ctx,
                &SiluArgs {
                    label: name,
                    x: &tb.e,
                    x_offset: 0,
                    y: &sil,
                    y_offset: 0,
                    n: g.slots * dim,
                },
            ))?;
            once.linear(
                w,
                &format!("{p}time_projection.1"),
                &sil,
                &tb.e0,
                g.slots,
                Activation::None,
            )?;
        }
        // Per-step copies of the step's rows (slot 1 + j) into the current tables.
        let mut step_copies = Vec::new();
        for tb in [&time_v, &time_a] {
            let (e_row, e0_row) = ((tb.dim * 4) as u64, (6 * tb.dim * 4) as u64);
            for (src, dst, row) in [(&tb.e, &tb.cur_e, e_row), (&tb.e0, &tb.cur_e0, e0_row)] {
                // Slot 0 (t = 0) is the same every step; copying it per step keeps
                // the recording uniform and costs one row.
                step_copies.push(StepCopy {
                    src: src.clone(),
                    src_base: 0,
                    src_step: 0,
                    dst: dst.clone(),
                    dst_off: 0,
                    bytes: row,
                });
                step_copies.push(StepCopy {
                    src: src.clone(),
                    src_base: row,
                    src_step: row,
                    dst: dst.clone(),
                    dst_off: row,
                    bytes: row,
                });
            }
        }
        step_copies.push(StepCopy {
            src: bufs.sigmas_all.clone(),
            src_base: 0,
            src_step: 16,
            dst: bufs.cur_sigmas.clone(),
            dst_off: 0,
            bytes: 16,
        });
        step_copies.push(StepCopy {
            src: bufs.steps_all.clone(),
            src_base: 0,
            src_step: 4,
            dst: bufs.cur_step.clone(),
            dst_off: 0,
            bytes: 4,
        });

        // ---- once: VL stream ---------------------------------------------------------
        // x_l = q[map[0]] (l = 0) or (q[map[l]] + z_{l-1}) / 2; h = RMS(x); Q, K, V;
        // norms; VL attention; z_l = x + O(attn). Only K/V are needed from the
        // last block, so its attention and output projection are skipped.
        let vl_layer = |l: usize| -> Result<Tensor> {
            let src = cfg.vl.layer_map[l];
            bufs.vl_hidden
                .slice(src * b * n * dvl, &[b * n, dvl], "vl.hidden[layer]")
        };
        let vl_rope = match cfg.vl.rope {
            VlRope::None => Rope::None,
            VlRope::OneD => Rope::Table {
                table: &rope_vl,
                pos_offset: 0,
                tokens_per_sample: n,
            },
        };
        let mut vl_ops = Ops {
            ctx,
            list: Vec::new(),
        };
        for (l, kv) in vl_cache.iter().enumerate() {
            let p = format!("vl.blocks.{l}.");
            let q_src = vl_layer(l)?;
            if l == 0 {
                vl_ops.push(copy_rows_gpu(
                    ctx,
                    &CopyRowsArgs {
                        label: "vl.x0",
                        src: &q_src,
                        src_rows: RowMap::dense(dvl),
                        dst: &zvl,
                        dst_rows: RowMap::dense(dvl),
                        m: b * n,
                        cols: dvl,
                    },
                ))?;
            } else {
                vl_ops.push(axpby_gpu(
                    ctx,
                    &AxpbyArgs {
                        label: "vl.x",
                        a: 0.5,
                        x1: &q_src,
                        x1_offset: 0,
                        b: 0.5,
                        x2: &zvl,
                        x2_offset: 0,
                        y: &zvl,
                        y_offset: 0,
                        n: b * n * dvl,
                    },
                ))?;
            }
            vl_ops.push(rmsnorm_gpu(
                ctx,
                &NormArgs::new(&format!("{p}norm"), &zvl, &h_vl, b * n, dvl, eps),
                w.get(&format!("{p}norm.weight"))?,
            ))?;
            let last = l + 1 == layers;
            if !last {
                vl_ops.linear_rows(
                    w,
                    &format!("{p}self_attn.q"),
                    &h_vl,
                    &q_vl,
                    RowMap::dense(hd),
                    b * n,
                )?;
            }
            vl_ops.linear_rows(
                w,
                &format!("{p}self_attn.k"),
                &h_vl,
                &cols(kv, 0)?,
                RowMap::dense(2 * hd),
                b * n,
            )?;
            vl_ops.linear_rows(
                w,
                &format!("{p}self_attn.v"),
                &h_vl,
                &cols(kv, hd)?,
                RowMap::dense(2 * hd),
                b * n,
            )?;
            if !last {
                vl_ops.push(qk_norm_rope_gpu(
                    ctx,
                    &QkNormRopeArgs {
                        label: &format!("{p}norm_q"),
                        x: &q_vl,
                        rows: RowMap::dense(hd),
                        m: b * n,
                        heads: cfg.heads,
                        head_dim: cfg.head_dim,
                        weight: w.get(&format!("{p}self_attn.norm_q.weight"))?,
                        eps,
                        rope: vl_rope,
                        threads: None,
                    },
                ))?;
            }
            vl_ops.push(qk_norm_rope_gpu(
                ctx,
                &QkNormRopeArgs {
                    label: &format!("{p}norm_k"),
                    x: kv,
                    rows: RowMap::dense(2 * hd),
                    m: b * n,
                    heads: cfg.heads,
                    head_dim: cfg.head_dim,
                    weight: w.get(&format!("{p}self_attn.norm_k.weight"))?,
                    eps,
                    rope: vl_rope,
                    threads: None,
                },
            ))?;
            if !last {
                vl_ops.push(attention::attention_gpu(
                    ctx,
                    &AttentionArgs::new(
                        &format!("{p}attn"),
                        cfg.heads,
                        cfg.head_dim,
                        [Some(&q_vl), None, None, Some(kv), None],
                        &o_vl,
                        &tiles_vl.qt,
                        &tiles_vl.kt,
                        tiles_vl.q_cap,
                    ),
                ))?;
                vl_ops.gemm(
                    &format!("{p}o"),
                    &o_vl,
                    RowMap::dense(hd),
                    w.get(&format!("{p}self_attn.o.weight"))?,
                    None,
                    &zvl,
                    RowMap::dense(dvl),
                    b * n,
                    Activation::None,
                    Output::Residual,
                    None,
                )?;
            }
        }

        // ---- once: text context K/V (cross-attention) ---------------------------------
        let mut ctx_ops = Ops {
            ctx,
            list: Vec::new(),
        };
        if let Some(text) = &bufs.text {
            let m = b * g.lt;
            ctx_ops.linear(
                w,
                "video.text_embedding.0",
                text,
                &ctx_hid,
                m,
                Activation::Gelu,
            )?;
            ctx_ops.linear(
                w,
                "video.text_embedding.2",
                &ctx_hid,
                &ctx_emb,
                m,
                Activation::None,
            )?;
            for (l, kv) in ctx_cache.iter().enumerate() {
                let p = format!("video.blocks.{l}.cross_attn.");
                // K and V side by side in the cache rows (ld 2 hd).
                let kv_rows = RowMap::dense(2 * hd);
                ctx_ops.linear_rows(w, &format!("{p}k"), &ctx_emb, &cols(kv, 0)?, kv_rows, m)?;
                ctx_ops.linear_rows(w, &format!("{p}v"), &ctx_emb, &cols(kv, hd)?, kv_rows, m)?;
                ctx_ops.push(qk_norm_rope_gpu(
                    ctx,
                    &QkNormRopeArgs {
                        label: &format!("{p}norm_k"),
                        x: kv,
                        rows: RowMap::dense(2 * hd),
                        m,
                        heads: cfg.heads,
                        head_dim: cfg.head_dim,
                        weight: w.get(&format!("{p}norm_k.weight"))?,
                        eps,
                        rope: Rope::None,
                        threads: None,
                    },
                ))?;
            }
        }

        // Cross-attention dispatch of block l for `rows` video rows per sample
        // (queries in cross_q, keys in the text cache).
        let cross_attn =
            |ops: &mut Ops, l: usize, x: &Tensor, rows: usize, tiles: &TileBuf| -> Result<()> {
                let p = format!("video.blocks.{l}.");
                let m = b * rows;
                let dense = RowMap::dense(dv);
                ops.push(layernorm_affine_gpu(
                    ctx,
                    &NormArgs::new(&format!("{p}norm3"), x, &h_v, m, dv, eps),
                    w.get(&format!("{p}norm3.weight"))?,
                    w.get(&format!("{p}norm3.bias"))?,
                ))?;
                ops.gemm(
                    &format!("{p}cross_attn.q"),
                    &h_v,
                    dense,
                    w.get(&format!("{p}cross_attn.q.weight"))?,
                    Some(w.get(&format!("{p}cross_attn.q.bias"))?),
                    &cross_q,
                    RowMap::dense(hd),
                    m,
                    Activation::None,
                    Output::Store,
                    None,
                )?;
                ops.push(qk_norm_rope_gpu(
                    ctx,
                    &QkNormRopeArgs {
                        label: &format!("{p}cross_attn.norm_q"),
                        x: &cross_q,
                        rows: RowMap::dense(hd),
                        m,
                        heads: cfg.heads,
                        head_dim: cfg.head_dim,
                        weight: w.get(&format!("{p}cross_attn.norm_q.weight"))?,
                        eps,
                        rope: Rope::None,
                        threads: None,
                    },
                ))?;
                ops.push(attention::attention_gpu(
                    ctx,
                    &AttentionArgs::new(
                        &format!("{p}cross_attn"),
                        cfg.heads,
                        cfg.head_dim,
                        [Some(&cross_q), Some(&ctx_cache[l]), None, None, None],
                        &cross_o,
                        &tiles.qt,
                        &tiles.kt,
                        tiles.q_cap,
                    ),
                ))?;
                ops.gemm(
                    &format!("{p}cross_attn.o"),
                    &cross_o,
                    RowMap::dense(hd),
                    w.get(&format!("{p}cross_attn.o.weight"))?,
                    Some(w.get(&format!("{p}cross_attn.o.bias"))?),
                    x,
                    dense,
                    m,
                    Activation::None,
                    Output::Residual,
                    None,
                )
            };

        // The pre-attention half of a Wan-style block (modulated LN, Q/K/V,
        // norms + rope) for `m` rows of stream `s` ("video" / "action").
        #[allow(clippy::too_many_arguments)]
        let block_qkv = |ops: &mut Ops,
                         s: &str,
                         l: usize,
                         x: &Tensor,
                         h: &Tensor,
                         m: usize,
                         dim: usize,
                         e0: &Tensor,
                         slots: &Tensor,
                         out: QkvOut<'_>,
                         rope: Rope<'_>|
         -> Result<()> {
            let p = format!("{s}.blocks.{l}.");
            let md = w.get(&format!("{p}modulation"))?;
            ops.push(layernorm_mod_gpu(
                ctx,
                &NormArgs::new(&format!("{p}norm1"), x, h, m, dim, eps),
                &Modulation::block(md, e0, slots, dim, 0),
            ))?;
            for (nm, y, rows) in [
                ("q", out.q, out.q_rows),
                ("k", out.k, out.kv_rows),
                ("v", out.v, out.kv_rows),
            ] {
                ops.linear_rows(w, &format!("{p}self_attn.{nm}"), h, y, rows, m)?;
            }
            for (nm, y, rows) in [("q", out.q, out.q_rows), ("k", out.k, out.kv_rows)] {
                ops.push(qk_norm_rope_gpu(
                    ctx,
                    &QkNormRopeArgs {
                        label: &format!("{p}norm_{nm}"),
                        x: y,
                        rows,
                        m,
                        heads: cfg.heads,
                        head_dim: cfg.head_dim,
                        weight: w.get(&format!("{p}self_attn.norm_{nm}.weight"))?,
                        eps,
                        rope,
                        threads: None,
                    },
                ))?;
            }
            Ok(())
        };
        // The post-attention half: gated output projection, (cross-attention),
        // modulated LN, FFN with gated residual.
        #[allow(clippy::too_many_arguments)]
        let block_out = |ops: &mut Ops,
                         s: &str,
                         l: usize,
                         x: &Tensor,
                         h: &Tensor,
                         ffn: &Tensor,
                         o: &Tensor,
                         m: usize,
                         dim: usize,
                         ffn_dim: usize,
                         e0: &Tensor,
                         slots: &Tensor,
                         cross: Option<(usize, &TileBuf)>|
         -> Result<()> {
            let p = format!("{s}.blocks.{l}.");
            let md = w.get(&format!("{p}modulation"))?;
            let dense = RowMap::dense(dim);
            let gate = |chunk: usize| Gate {
                weight: Some((md, chunk * dim)),
                table: e0,
                table_offset: chunk * dim,
                table_ld: 6 * dim,
                slots,
            };
            ops.gemm(
                &format!("{p}self_attn.o"),
                o,
                RowMap::dense(hd),
                w.get(&format!("{p}self_attn.o.weight"))?,
                Some(w.get(&format!("{p}self_attn.o.bias"))?),
                x,
                dense,
                m,
                Activation::None,
                Output::Gated,
                Some(gate(2)),
            )?;
            if let Some((rows, tiles)) = cross {
                cross_attn(ops, l, x, rows, tiles)?;
            }
            ops.push(layernorm_mod_gpu(
                ctx,
                &NormArgs::new(&format!("{p}norm2"), x, h, m, dim, eps),
                &Modulation::block(md, e0, slots, dim, 3),
            ))?;
            ops.gemm(
                &format!("{p}ffn.0"),
                h,
                dense,
                w.get(&format!("{p}ffn.0.weight"))?,
                Some(w.get(&format!("{p}ffn.0.bias"))?),
                ffn,
                RowMap::dense(ffn_dim),
                m,
                Activation::Gelu,
                Output::Store,
                None,
            )?;
            ops.gemm(
                &format!("{p}ffn.2"),
                ffn,
                RowMap::dense(ffn_dim),
                w.get(&format!("{p}ffn.2.weight"))?,
                Some(w.get(&format!("{p}ffn.2.bias"))?),
                x,
                dense,
                m,
                Activation::None,
                Output::Gated,
                Some(gate(5)),
            )
        };

        // ---- once: condition frame embedding (and, isolated, its blocks) -------------
        let geom_cond = PatchGeometry {
            batch: b,
            chans: c,
            frames: cfg.video.cond_frames,
            height: hh,
            width: ww,
            patch: cfg.video.patch,
        };
        let geom_future = PatchGeometry {
            frames: cfg.video.future_frames,
            ..geom_cond
        };
        let mut cond_ops = Ops {
            ctx,
            list: Vec::new(),
        };
        cond_ops.push(patchify_gpu(
            ctx,
            &PatchifyArgs {
                label: "condition",
                latent: &bufs.cond_latent,
                geometry: geom_cond,
                tokens: &tok,
                token_rows: RowMap::dense(cpp),
            },
        ))?;
        let patch_w = w.get("video.patch_embedding.weight")?.reshape(&[dv, cpp])?;
        cond_ops.gemm(
            "video.patch_embedding(condition)",
            &tok,
            RowMap::dense(cpp),
            &patch_w,
            Some(w.get("video.patch_embedding.bias")?),
            &xc0,
            RowMap::dense(dv),
            b * g.tc,
            Activation::None,
            Output::Store,
            None,
        )?;
        if !g.full {
            // Isolated: the condition rows through every block at t = 0; each
            // block's K/V land in the cache. The pass runs on its own residual
            // buffer so that xc0 stays the embedded condition.
            let tiles = tiles_cond
                .as_ref()
                .expect("isolated mode has condition tiles");
            let m = b * g.tc;
            let xc = &xv_cond_scratch(ctx, &mut persistent, b * g.tc, dv)?;
            cond_ops.push(copy_rows_gpu(
                ctx,
                &CopyRowsArgs {
                    label: "x.condition",
                    src: &xc0,
                    src_rows: RowMap::dense(dv),
                    dst: xc,
                    dst_rows: RowMap::dense(dv),
                    m,
                    cols: dv,
                },
            ))?;
            let rope = Rope::Table {
                table: &rope_v,
                pos_offset: 0,
                tokens_per_sample: g.tc,
            };
            for (l, kv) in cond_cache.iter().enumerate() {
                block_qkv(
                    &mut cond_ops,
                    "video",
                    l,
                    xc,
                    &h_v,
                    m,
                    dv,
                    &time_v.e0,
                    &slots_zero,
                    QkvOut {
                        q: &q_c,
                        q_rows: RowMap::dense(hd),
                        k: &cols(kv, 0)?,
                        v: &cols(kv, hd)?,
                        kv_rows: RowMap::dense(2 * hd),
                    },
                    rope,
                )?;
                if l + 1 == layers {
                    break; // only the last block's K/V are read
                }
                let o = attn_o.slice(0, &[m, hd], "attn.out(condition)")?;
                cond_ops.push(attention::attention_gpu(
                    ctx,
                    &AttentionArgs::new(
                        &format!("video.blocks.{l}.attn(condition)"),
                        cfg.heads,
                        cfg.head_dim,
                        [Some(&q_c), None, Some(kv), None, None],
                        &o,
                        &tiles.qt,
                        &tiles.kt,
                        tiles.q_cap,
                    ),
                ))?;
                block_out(
                    &mut cond_ops,
                    "video",
                    l,
                    xc,
                    &h_v,
                    &ffn_v,
                    &o,
                    m,
                    dv,
                    cfg.video.ffn_dim,
                    &time_v.e0,
                    &slots_zero,
                    tiles_cross_cond.as_ref().map(|t| (g.tc, t)),
                )?;
            }
        }

        // ---- once: action template (state token, registers) ---------------------------
        let mut tmpl_ops = Ops {
            ctx,
            list: Vec::new(),
        };
        let sd = cfg.action.state_dim;
        tmpl_ops.gemm(
            "action.state_embedding",
            &bufs.state,
            RowMap::dense(sd),
            w.get("action.state_embedding.weight")?,
            Some(w.get("action.state_embedding.bias")?),
            &xa_template,
            RowMap::grouped(da, 1, g.ta, 0),
            b,
            Activation::None,
            Output::Store,
            None,
        )?;
        if cfg.action.registers > 0 {
            let r = cfg.action.registers;
            tmpl_ops.push(copy_rows_gpu(
                ctx,
                &CopyRowsArgs {
                    label: "action.registers",
                    src: w.get("action.registers")?,
                    src_rows: RowMap::grouped(da, r, 0, 0),
                    dst: &xa_template,
                    dst_rows: RowMap::grouped(da, r, g.ta, 1 + g.chunk),
                    m: b * r,
                    cols: da,
                },
            ))?;
        }

        // ---- step: stream inputs -------------------------------------------------------
        // Video: future tokens = patch embedding of the current latent; in full
        // mode the condition rows are the (call-constant) embedded condition.
        let fut_rows = RowMap::grouped(dv, g.tf, g.tv, g.f0);
        step.push(patchify_gpu(
            ctx,
            &PatchifyArgs {
                label: "future",
                latent: &bufs.x_video,
                geometry: geom_future,
                tokens: &tok,
                token_rows: RowMap::dense(cpp),
            },
        ))?;
        step.gemm(
            "video.patch_embedding(future)",
            &tok,
            RowMap::dense(cpp),
            &patch_w,
            Some(w.get("video.patch_embedding.bias")?),
            &xv,
            fut_rows,
            b * g.tf,
            Activation::None,
            Output::Store,
            None,
        )?;
        if g.full {
            step.push(copy_rows_gpu(
                ctx,
                &CopyRowsArgs {
                    label: "x.video(condition)",
                    src: &xc0,
                    src_rows: RowMap::dense(dv),
                    dst: &xv,
                    dst_rows: RowMap::grouped(dv, g.tc, g.tv, 0),
                    m: b * g.tc,
                    cols: dv,
                },
            ))?;
        }
        // Action: template rows, then the chunk tokens from the noisy chunk.
        step.push(copy_rows_gpu(
            ctx,
            &CopyRowsArgs {
                label: "x.action",
                src: &xa_template,
                src_rows: RowMap::dense(da),
                dst: &xa,
                dst_rows: RowMap::dense(da),
                m: b * g.ta,
                cols: da,
            },
        ))?;
        step.gemm(
            "action.action_embedding",
            &bufs.x_action,
            RowMap::dense(adim),
            w.get("action.action_embedding.weight")?,
            Some(w.get("action.action_embedding.bias")?),
            &xa,
            RowMap::grouped(da, g.chunk, g.ta, 1),
            b * g.chunk,
            Activation::None,
            Output::Store,
            None,
        )?;

        // ---- step: blocks ---------------------------------------------------------------
        let rope_video = Rope::Table {
            table: &rope_v,
            pos_offset: if g.full { 0 } else { g.tc },
            tokens_per_sample: g.tv,
        };
        let rope_action = match cfg.action.rope {
            ActionRope::OneD => Rope::Table {
                table: &rope_a,
                pos_offset: 0,
                tokens_per_sample: g.ta,
            },
            ActionRope::None => Rope::None,
        };
        let mut joint = Vec::new();
        let qkv3 = RowMap::dense(3 * hd);
        for (l, vl_kv) in vl_cache.iter().enumerate() {
            block_qkv(
                &mut step,
                "video",
                l,
                &xv,
                &h_v,
                rows_v,
                dv,
                &time_v.cur_e0,
                &bufs.slots_video,
                QkvOut {
                    q: &qkv_v,
                    q_rows: qkv3,
                    k: &cols(&qkv_v, hd)?,
                    v: &cols(&qkv_v, 2 * hd)?,
                    kv_rows: qkv3,
                },
                rope_video,
            )?;
            block_qkv(
                &mut step,
                "action",
                l,
                &xa,
                &h_a,
                rows_a,
                da,
                &time_a.cur_e0,
                &bufs.slots_action,
                QkvOut {
                    q: &qkv_a,
                    q_rows: qkv3,
                    k: &cols(&qkv_a, hd)?,
                    v: &cols(&qkv_a, 2 * hd)?,
                    kv_rows: qkv3,
                },
                rope_action,
            )?;
            let tel = TelemetryOut {
                buffer: &bufs.telemetry,
                base: l * tel_tiles * cfg.heads * 5,
                step_stride: tel_per_step,
            };
            let label = format!("blocks.{l}.joint_attn");
            let args = AttentionArgs {
                telemetry: Some(tel),
                step: Some(&bufs.cur_step),
                ..AttentionArgs::new(
                    &label,
                    cfg.heads,
                    cfg.head_dim,
                    [
                        Some(&qkv_v),
                        Some(&qkv_a),
                        cond_cache.get(l),
                        Some(vl_kv),
                        None,
                    ],
                    &attn_o,
                    &tiles_joint.qt,
                    &tiles_joint.kt,
                    tiles_joint.q_cap,
                )
            };
            let params = attention::attention_params(ctx, &args)?;
            let index = step.push(attention::attention_gpu(ctx, &args))?;
            joint.push(JointAttention {
                index,
                layer: l,
                slots: [
                    Some(qkv_v.clone()),
                    Some(qkv_a.clone()),
                    cond_cache.get(l).cloned(),
                    Some(vl_kv.clone()),
                ],
                tel_base: l * tel_tiles * cfg.heads * 5,
                params,
            });
            let o_video = attn_o.slice(0, &[rows_v, hd], "attn.out(video)")?;
            let o_action = attn_o.slice(rows_v * hd, &[rows_a, hd], "attn.out(action)")?;
            block_out(
                &mut step,
                "video",
                l,
                &xv,
                &h_v,
                &ffn_v,
                &o_video,
                rows_v,
                dv,
                cfg.video.ffn_dim,
                &time_v.cur_e0,
                &bufs.slots_video,
                tiles_cross.as_ref().map(|t| (g.tv, t)),
            )?;
            block_out(
                &mut step,
                "action",
                l,
                &xa,
                &h_a,
                &ffn_a,
                &o_action,
                rows_a,
                da,
                cfg.action.ffn_dim,
                &time_a.cur_e0,
                &bufs.slots_action,
                None,
            )?;
        }

        // ---- step: heads --------------------------------------------------------------
        // Video head on the future rows: v = Linear(LN(x)(1 + scale) + shift),
        // (shift, scale) = head.modulation + e; unpatchified into the latent layout.
        let hmod_v = w.get("video.head.modulation")?;
        let mut na = NormArgs::new("video.head.norm", &xv, &h_v, b * g.tf, dv, eps);
        na.x_rows = fut_rows;
        step.push(layernorm_mod_gpu(
            ctx,
            &na,
            &Modulation::head(hmod_v, &time_v.cur_e, &slots_future, dv),
        ))?;
        step.linear(
            w,
            "video.head.head",
            &h_v,
            &vhead,
            b * g.tf,
            Activation::None,
        )?;
        step.push(unpatchify_gpu(
            ctx,
            &UnpatchifyArgs {
                label: "video.head",
                tokens: &vhead,
                token_rows: RowMap::dense(cpp),
                geometry: geom_future,
                latent: &v_video,
            },
        ))?;
        // Action head on the chunk rows.
        let chunk_rows = RowMap::grouped(da, g.chunk, g.ta, 1);
        let mut na = NormArgs::new("action.head.norm", &xa, &h_a, b * g.chunk, da, eps);
        na.x_rows = chunk_rows;
        step.push(layernorm_mod_gpu(
            ctx,
            &na,
            &Modulation::head(
                w.get("action.head.modulation")?,
                &time_a.cur_e,
                &bufs.slots_chunk,
                da,
            ),
        ))?;
        // Its rows [B*chunk, action_dim] are v_action's layout: written in place.
        step.linear(
            w,
            "action.head.head",
            &h_a,
            &v_action,
            b * g.chunk,
            Activation::None,
        )?;

        // ---- tail: phase head -------------------------------------------------------
        if cfg.action.phase_head_dim > 0 {
            tail.push(mean_rows_gpu(
                ctx,
                &MeanRowsArgs {
                    x: &xa,
                    x_rows: RowMap::dense(da),
                    out: &phase_mean,
                    groups: b,
                    rows: g.ta,
                    cols: da,
                },
            ))?;
            tail.linear(
                w,
                "action.phase_head.0",
                &phase_mean,
                &phase_hid,
                b,
                Activation::Silu,
            )?;
            tail.linear(
                w,
                "action.phase_head.2",
                &phase_hid,
                &bufs.phase,
                b,
                Activation::None,
            )?;
        }

        // Assemble: once = time embeddings, template, VL, text, condition.
        let mut once_list = once.list;
        once_list.extend(tmpl_ops.list);
        let mut pre = vl_ops.list;
        pre.extend(ctx_ops.list);
        pre.extend(cond_ops.list);
        let (once_list, step_list) = if options.recompute {
            // Everything cached is recomputed at the start of every step.
            let mut s = pre;
            let shift = s.len();
            s.extend(step.list);
            for j in &mut joint {
                j.index += shift;
            }
            (once_list, s)
        } else {
            once_list.extend(pre);
            (once_list, step.list)
        };

        let slot_len = SlotLens {
            joint: [
                qkv_v.numel(),
                qkv_a.numel(),
                cond_cache.first().map_or(0, |t| t.numel()),
                vl_cache[0].numel(),
                0,
            ],
            vl: [q_vl.numel(), 0, 0, vl_cache[0].numel(), 0],
            cond: [
                q_c.numel(),
                0,
                cond_cache.first().map_or(0, |t| t.numel()),
                0,
                0,
            ],
            cross_q: cross_q.numel(),
            cross_k: ctx_cache.first().map_or(0, |t| t.numel()),
        };
        let capture_src = CaptureSources {
            qkv_video: qkv_v.clone(),
            qkv_action: qkv_a.clone(),
            cond_cache: cond_cache.clone(),
            vl_cache: vl_cache.clone(),
            attn_out: attn_o.clone(),
            tel_per_step,
        };
        Ok(Plan {
            cfg,
            shape,
            slot_len,
            capture_src,
            options,
            once: once_list,
            step: step_list,
            tail: tail.list,
            step_copies,
            joint,
            tiles_joint,
            tiles_vl,
            tiles_cond,
            tiles_cross,
            tiles_cross_cond,
            tel_tiles,
            time_v,
            time_a,
            bufs,
            flow: std::sync::Mutex::new(HashMap::new()),
            v_video,
            v_action,
            arena,
            cache_bytes,
            persistent_bytes: persistent,
        })
    }

    /// The flow-step dispatch for an RTC variant (built once per variant).
    pub(crate) fn flow_dispatch(
        &self,
        ctx: &Context,
        rtc: Option<&crate::flow::Rtc>,
    ) -> Result<std::sync::Arc<Dispatch>> {
        use crate::flow::RtcMode;
        let key: FlowKey = match rtc {
            None => (0, 0),
            Some(r) if r.mode == RtcMode::Inpaint => (1, 0),
            Some(r) => (2, (r.beta as f32).to_bits()),
        };
        let mut cache = self
            .flow
            .lock()
            .map_err(|_| Error::Internal("flow cache poisoned".into()))?;
        if let Some(d) = cache.get(&key) {
            return Ok(d.clone());
        }
        let b = &self.bufs;
        let rtc_args = match key.0 {
            0 => RtcArgs::None,
            1 => RtcArgs::Inpaint {
                delay: &b.rtc_delay,
                prefix: &b.rtc_prefix,
            },
            _ => RtcArgs::Guided {
                weights: &b.rtc_weights,
                prefix: &b.rtc_prefix,
                beta: f32::from_bits(key.1),
            },
        };
        let d = std::sync::Arc::new(flow_step_gpu(
            ctx,
            &FlowStepArgs {
                label: "flow",
                x_video: &b.x_video,
                v_video: &self.v_video,
                x_action: &b.x_action,
                v_action: &self.v_action,
                batch: self.shape.batch,
                chunk: self.cfg.action.chunk,
                action_dim: self.cfg.action.action_dim,
                sigmas: &b.cur_sigmas,
                rtc: rtc_args,
            },
        )?);
        cache.insert(key, d.clone());
        Ok(d)
    }

    /// Dispatches per step (blocks, heads, flow) and per call.
    pub fn dispatch_counts(&self) -> (usize, usize, usize) {
        (self.once.len(), self.step.len() + 1, self.tail.len())
    }

    pub(crate) fn geom(&self) -> Geom {
        Geom::new(&self.cfg, &self.shape)
    }

    pub(crate) fn slot_lengths(&self) -> SlotLens {
        self.slot_len
    }

    /// Streams of the cross-attention: `rows` video query rows per sample in
    /// slot 0 (`cross.q`), all text-context keys in slot 1 (the text cache).
    pub(crate) fn cross_streams(&self, rows: usize) -> Vec<Stream> {
        let g = self.geom();
        let hd = g.hd;
        vec![
            Stream {
                name: "video".into(),
                slot: 0,
                q_base: 0,
                k_base: 0,
                v_base: 0,
                ld: hd,
                sample_rows: rows,
                rows: vec![rows; g.b],
                width: hd,
                source: None,
                image_mask: None,
                o_base: 0,
                o_ld: hd,
                inject_row0: 0,
                q_place: None,
            },
            Stream {
                name: "text".into(),
                slot: 1,
                q_base: 0,
                k_base: 0,
                v_base: hd,
                ld: 2 * hd,
                sample_rows: g.lt,
                rows: vec![g.lt; g.b],
                width: hd,
                source: None,
                image_mask: None,
                o_base: 0,
                o_ld: hd,
                inject_row0: 0,
                q_place: None,
            },
        ]
    }
}

/// The residual buffer of the isolated condition pass.
fn xv_cond_scratch(ctx: &Context, persistent: &mut u64, rows: usize, dim: usize) -> Result<Tensor> {
    let t = ctx.zeros("x.condition", &[rows, dim], Dtype::F32)?;
    *persistent += t.byte_size();
    Ok(t)
}

/// Write a tile list into its buffers, zero-padding unused query tiles.
pub(crate) fn write_tiles(ctx: &Context, tb: &TileBuf, tl: &TileList, what: &str) -> Result<()> {
    if tl.n_qtiles > tb.q_cap || tl.ktiles.len() / KT > tb.k_cap {
        return Err(Error::Internal(format!(
            "{what} tile list ({} query, {} key tiles) exceeds the plan's capacity ({}, {})",
            tl.n_qtiles,
            tl.ktiles.len() / KT,
            tb.q_cap,
            tb.k_cap
        )));
    }
    let mut q = tl.qtiles.clone();
    q.resize(tb.q_cap.max(1) * QT, 0);
    ctx.write_bytes(&tb.qt, bytemuck::cast_slice(&q))?;
    if !tl.ktiles.is_empty() {
        ctx.write_bytes(&tb.kt, bytemuck::cast_slice(&tl.ktiles))?;
    }
    Ok(())
}

/// The stream layout of the per-step joint attention for the given VL
/// lengths and image masks (rows of VL keys per sample, image flags).
pub(crate) fn joint_streams(
    plan: &Plan,
    vl_lengths: &[usize],
    image_mask: &[Vec<bool>],
) -> Vec<Stream> {
    let g = plan.geom();
    let hd = g.hd;
    let mut v = vec![
        Stream {
            name: "future".into(),
            slot: 0,
            q_base: g.f0 * 3 * hd,
            k_base: g.f0 * 3 * hd + hd,
            v_base: g.f0 * 3 * hd + 2 * hd,
            ld: 3 * hd,
            sample_rows: g.tv,
            rows: vec![g.tf; g.b],
            width: hd,
            source: Some(attention::Source::Future),
            image_mask: None,
            o_base: g.f0 * hd,
            o_ld: hd,
            // Injected K/V mirror the live video rows: future rows start at f0.
            inject_row0: g.f0,
            q_place: None,
        },
        Stream {
            name: "action".into(),
            slot: 1,
            q_base: 0,
            k_base: hd,
            v_base: 2 * hd,
            ld: 3 * hd,
            sample_rows: g.ta,
            rows: vec![g.ta; g.b],
            width: hd,
            source: Some(attention::Source::Action),
            image_mask: None,
            o_base: g.b * g.tv * hd,
            o_ld: hd,
            inject_row0: 0,
            q_place: None,
        },
        Stream {
            name: "vl".into(),
            slot: 3,
            q_base: 0,
            k_base: 0,
            v_base: hd,
            ld: 2 * hd,
            sample_rows: g.n,
            rows: vl_lengths.to_vec(),
            width: hd,
            source: Some(attention::Source::VlText),
            image_mask: Some(image_mask.to_vec()),
            o_base: 0,
            o_ld: hd,
            inject_row0: 0,
            q_place: Some((0, 0, hd)),
        },
    ];
    v.push(if g.full {
        Stream {
            name: "condition".into(),
            slot: 0,
            q_base: 0,
            k_base: hd,
            v_base: 2 * hd,
            ld: 3 * hd,
            sample_rows: g.tv,
            rows: vec![g.tc; g.b],
            width: hd,
            source: Some(attention::Source::Condition),
            image_mask: None,
            o_base: 0,
            o_ld: hd,
            inject_row0: 0,
            q_place: None,
        }
    } else {
        Stream {
            name: "condition".into(),
            slot: 2,
            q_base: 0,
            k_base: 0,
            v_base: hd,
            ld: 2 * hd,
            sample_rows: g.tc,
            rows: vec![g.tc; g.b],
            width: hd,
            source: Some(attention::Source::Condition),
            image_mask: None,
            o_base: 0,
            o_ld: hd,
            inject_row0: 0,
            q_place: Some((0, 0, hd)),
        }
    });
    v
}

/// Visibility of the per-step joint attention.
pub(crate) fn joint_queries(plan: &Plan) -> (&'static [&'static str], Visibility) {
    let full = plan.geom().full;
    let vis = Visibility::spec(full);
    if full {
        (&["condition", "future", "action"], vis)
    } else {
        (&["future", "action"], vis)
    }
}
