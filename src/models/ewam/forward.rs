//! The EWAM policy call recorded into a graph, phase by phase:
//!
//! ```text
//! time      time embeddings e, e0 of every timestep row [t = 0, t_0 .. t_{N-1}]
//! template  action template (state token, registers)
//! vl        VL stream, all blocks          -> VL K/V cache per layer (asymmetric)
//! text      text context (cross_attn)      -> text K/V cache per layer
//! condition condition frame (isolated)     -> condition K/V cache per layer
//! step      stream inputs, every block (one joint attention each; under the
//!           bidirectional mask the VL rows run in every block too), heads
//! tail      phase head on the last step's action stream; the subtask
//!           decoder's memory and every greedy token (post-trained models)
//! ```
//!
//! Per-token timesteps are per-row *timestep rows* of the time tables: row 0
//! is t = 0 (condition tokens, RTC-inpainted chunk tokens), row 1 the step's
//! timestep; every modulation reads `block.modulation + e0[timestep[row]]`.

use ewam_kernels::attention::KT;
use ewam_kernels::attention::QT;
use ewam_kernels::embed::freq_pieces;
use ewam_kernels::gemm::Activation;
use ewam_kernels::patch::PatchGeometry;
use ewam_kernels::rope::{rope1d_table, rope3d_table};
use ewam_kernels::RowMap;
use ewam_kernels::{Dtype, Result};

use super::block::{QkvOut, StreamRows};
use super::layout::{input, Geom, JointLayout, PlanShape, TileCaps};
use super::subtask_forward::SubtaskBufs;
use super::weights::{EwamWeights, HeadWeights, Linear, TimeWeights, VlBlockWeights};
use crate::graph::{
    linear, Attention, Axpby, CheckFinite, CopyRows, Gemm, Graph, MeanRows, Modulation, Norm,
    Patch, QkNorm, RopeTable, Silu, Telemetry, Tiles, TimeEmbed, Val, HERE,
};
use crate::models::ewam::{ActionRope, Config, VlRope};

/// Time-embedding tables of one stream: rows are timestep rows.
#[derive(Debug, Clone)]
pub struct TimeBufs {
    /// `[timestep rows, 3]` time pieces, written per call.
    pub times: Val,
    /// `[freq_dim / 2, 3]` frequency pieces.
    pub freqs: Val,
    /// `e [rows, dim]` and `e0 [rows, 6 dim]` of every timestep row.
    pub e: Val,
    pub e0: Val,
    /// The two rows the blocks read: row 0 (t = 0) and row 1 (this step).
    pub cur_e: Val,
    pub cur_e0: Val,
    pub dim: usize,
    pub freq_dim: usize,
}

/// Buffers that live for the plan: inputs, state, tables, caches, outputs.
#[derive(Debug, Clone)]
pub struct Bufs {
    /// `[source_layers, B, N, vl.dim]` (the input transposed so a layer's rows are contiguous).
    pub vl_hidden: Val,
    pub cond_latent: Val,
    /// `[B, state_dim]`
    pub state: Val,
    /// `[B, Lt, text_dim]`
    pub text: Option<Val>,
    /// Flow state: `[B, C, Ff, H, W]` and `[B, chunk, action_dim]`.
    pub x_video: Val,
    pub x_action: Val,
    /// Velocities of the flow step.
    pub v_video: Val,
    pub v_action: Val,
    /// RTC prefix `[B, chunk, action_dim]`, delay u32 `[B]`, soft mask `[B, chunk]`.
    pub rtc_prefix: Val,
    pub rtc_delay: Val,
    pub rtc_weights: Val,
    /// Timestep row of every video row (per step), action row, chunk row.
    pub timestep_video: Val,
    pub timestep_action: Val,
    pub timestep_chunk: Val,
    /// Zeros (t = 0) for the condition and text rows; ones for the future head rows.
    pub timestep_zero: Val,
    pub timestep_future: Val,
    /// Per-call tables: sigmas `[max_steps, 4]`, step index `[max_steps]`, and the current step's.
    pub sigmas_all: Val,
    pub steps_all: Val,
    pub cur_sigmas: Val,
    pub cur_step: Val,
    /// `[B]`
    pub phase: Val,
    /// `[max_steps, layers, telemetry tiles, heads, 5]` of the joint attention.
    pub telemetry: Val,
    /// `[layers, VL query tiles, heads, 5]` of the VL stream's own pass
    /// (asymmetric mask).
    pub telemetry_vl: Option<Val>,
    /// `[layers, condition query tiles, heads, 5]` of the isolated
    /// condition pass.
    pub telemetry_cond: Option<Val>,
    /// u32 `[4, B]`: non-finite counts of `action`, `video.future_latent`
    /// and `phase` per sample (reset to 0 every call), then the first
    /// non-finite residual stream per sample as `step * 2 layers + 2 block +
    /// stream` ([`ewam_kernels::check::NONE`] when none; written only by
    /// plans that check activations).
    pub checks: Val,
    /// Residual streams: per-step video and action rows, the action
    /// template, the embedded condition, the isolated condition pass, VL.
    pub xv: Val,
    pub xa: Val,
    pub xa_template: Val,
    pub xc0: Val,
    pub x_condition: Option<Val>,
    pub zvl: Val,
    pub time_video: TimeBufs,
    pub time_action: TimeBufs,
    /// RoPE tables.
    pub rope_video: Val,
    pub rope_action: Val,
    pub rope_vl: Val,
    /// K/V caches per layer `[rows, 2 HD]` (K then V); the VL stream's
    /// only under the asymmetric mask.
    pub vl_cache: Vec<Val>,
    pub cond_cache: Vec<Val>,
    pub text_cache: Vec<Val>,
    pub tiles_joint: Tiles,
    pub tiles_vl: Option<Tiles>,
    pub tiles_cond: Option<Tiles>,
    pub tiles_cross: Option<Tiles>,
    pub tiles_cross_cond: Option<Tiles>,
    /// The subtask decoder's tables and state (models with one).
    pub subtask: Option<SubtaskBufs>,
}

/// Temporaries, placed by liveness.
#[derive(Debug, Clone)]
pub struct Temps {
    pub h_video: Val,
    pub h_action: Val,
    pub qkv_video: Val,
    pub qkv_action: Val,
    pub q_condition: Val,
    pub attn_out: Val,
    pub ffn_video: Val,
    pub ffn_action: Val,
    pub cross_q: Val,
    pub cross_o: Val,
    pub h_vl: Val,
    pub q_vl: Val,
    pub o_vl: Val,
    /// The VL rows' fused Q/K/V `[B n, 3 HD]` (bidirectional mask).
    pub qkv_vl: Option<Val>,
    pub tokens: Val,
    pub head_video: Val,
    pub time_emb: Val,
    pub time_hidden: Val,
    pub time_silu: Val,
    pub text_hidden: Val,
    pub text_embedded: Val,
    pub phase_mean: Val,
    pub phase_hidden: Val,
}

/// What the forward reads: config, layout, weights and buffers.
pub struct Fwd {
    pub cfg: Config,
    pub layout: JointLayout,
    pub w: EwamWeights,
    pub b: Bufs,
    pub t: Temps,
    pub heads: usize,
    pub head_dim: usize,
    pub eps: f32,
    pub telemetry_per_step: usize,
    /// Check the residual streams after every block of every step.
    pub check_activations: bool,
    /// Apply the modulated LayerNorms of skinny rows (at most
    /// [`ewam_kernels::gemm_coop::SKINNY_M`]) while the matrix-unit GEMM
    /// that reads them stages its input, instead of a launch of their own
    /// (the f16 precision, where every GEMM runs on the matrix units).
    pub fuse_ln: bool,
}

fn tiles(g: &mut Graph, name: &str, caps: TileCaps) -> Tiles {
    Tiles {
        qt: g.persistent(&format!("{name}.qtiles"), &[caps.q.max(1) * QT], Dtype::U32),
        kt: g.persistent(&format!("{name}.ktiles"), &[caps.k.max(1) * KT], Dtype::U32),
        q_cap: caps.q,
        k_cap: caps.k,
    }
}

fn time_bufs(g: &mut Graph, name: &str, rows: usize, dim: usize, freq_dim: usize) -> TimeBufs {
    let f32_ = Dtype::F32;
    TimeBufs {
        times: g.persistent(&format!("{name}.times"), &[rows, 3], f32_),
        freqs: g.constant_f32(
            &format!("{name}.freqs"),
            &[freq_dim / 2, 3],
            freq_pieces(freq_dim),
        ),
        e: g.persistent(&format!("{name}.e"), &[rows, dim], f32_),
        e0: g.persistent(&format!("{name}.e0"), &[rows, 6 * dim], f32_),
        cur_e: g.persistent(&format!("{name}.e.current"), &[2, dim], f32_),
        cur_e0: g.persistent(&format!("{name}.e0.current"), &[2, 6 * dim], f32_),
        dim,
        freq_dim,
    }
}

/// Per-layer slices `[rows, 2 HD]` of one cache buffer.
fn caches(g: &mut Graph, name: &str, layers: usize, rows: usize, hd: usize) -> Result<Vec<Val>> {
    let all = g.cache(name, &[layers, rows, 2 * hd], Dtype::F32);
    (0..layers)
        .map(|l| all.slice(l * rows * 2 * hd, &[rows, 2 * hd]))
        .collect()
}

impl Bufs {
    pub fn declare(
        g: &mut Graph,
        cfg: &Config,
        shape: &PlanShape,
        lay: &JointLayout,
    ) -> Result<Bufs> {
        let (ge, f32_, u32_) = (&lay.g, Dtype::F32, Dtype::U32);
        let (b, n, hd, layers) = (ge.b, ge.n, ge.hd, cfg.layers);
        let (dv, da) = (cfg.video.dim, cfg.action.dim);
        let (c, hh, ww) = (
            cfg.video.latent_channels,
            cfg.video.latent_height,
            cfg.video.latent_width,
        );
        let (adim, chunk) = (cfg.action.action_dim, ge.chunk);
        let future = [b, c, cfg.video.future_frames, hh, ww];
        let tel_per_step = layers * lay.telemetry_tiles() * cfg.heads * 5;
        let frames = cfg.cond_token_frames() + cfg.future_token_frames();
        let (gh, gw) = (hh / cfg.video.patch[1], ww / cfg.video.patch[2]);
        let half = cfg.head_dim / 2;
        Ok(Bufs {
            vl_hidden: g.persistent("vl.hidden", &[cfg.vl.source_layers, b, n, cfg.vl.dim], f32_),
            cond_latent: g.persistent(
                "video.cond_latent",
                &[b, c, cfg.video.cond_frames, hh, ww],
                f32_,
            ),
            state: g.persistent("action.state", &[b, cfg.action.state_dim], f32_),
            text: (ge.lt > 0)
                .then(|| g.persistent("text.context", &[b, ge.lt, cfg.video.text_dim], f32_)),
            x_video: g.persistent("x_video", &future, f32_),
            x_action: g.persistent("x_action", &[b, chunk, adim], f32_),
            v_video: g.persistent("v.video", &future, f32_),
            v_action: g.persistent("v.action", &[b, chunk, adim], f32_),
            rtc_prefix: g.persistent("rtc.prefix", &[b, chunk, adim], f32_),
            rtc_delay: g.persistent("rtc.delay", &[b], u32_),
            rtc_weights: g.persistent("rtc.weights", &[b, chunk], f32_),
            timestep_video: g.persistent("timestep.video", &[b * ge.tv], u32_),
            timestep_action: g.persistent("timestep.action", &[b * ge.ta], u32_),
            timestep_chunk: g.persistent("timestep.chunk", &[b * chunk], u32_),
            timestep_zero: g.persistent("timestep.zero", &[b * ge.tc.max(ge.lt).max(1)], u32_),
            timestep_future: g.constant_u32("timestep.future", &[b * ge.tf], vec![1; b * ge.tf]),
            sigmas_all: g.persistent("sigmas", &[shape.max_steps, 4], f32_),
            steps_all: g.persistent("steps", &[shape.max_steps], u32_),
            cur_sigmas: g.persistent("sigmas.current", &[4], f32_),
            cur_step: g.persistent("step.current", &[1], u32_),
            phase: g.persistent("phase", &[b], f32_),
            telemetry: g.persistent("telemetry", &[shape.max_steps * tel_per_step], f32_),
            telemetry_vl: (!ge.vl_per_step).then(|| {
                let n = layers * lay.vl_caps().q * cfg.heads * 5;
                g.persistent("telemetry.vl", &[n], f32_)
            }),
            telemetry_cond: (!ge.full).then(|| {
                let n = layers * lay.cond_caps().q * cfg.heads * 5;
                g.persistent("telemetry.condition", &[n], f32_)
            }),
            checks: g.persistent("check.flags", &[4 * b], u32_),
            xv: g.persistent("x.video", &[b * ge.tv, dv], f32_),
            xa: g.persistent("x.action", &[b * ge.ta, da], f32_),
            xa_template: g.persistent("x.action.template", &[b * ge.ta, da], f32_),
            xc0: g.persistent("x.cond.embedded", &[b * ge.tc, dv], f32_),
            x_condition: (!ge.full).then(|| g.persistent("x.condition", &[b * ge.tc, dv], f32_)),
            zvl: g.persistent("z.vl", &[b * n, cfg.vl.dim], f32_),
            time_video: time_bufs(g, "video.time", ge.timestep_rows, dv, cfg.video.freq_dim),
            time_action: time_bufs(g, "action.time", ge.timestep_rows, da, cfg.action.freq_dim),
            rope_video: g.constant_f32(
                "rope3d",
                &[ge.tc + ge.tf, half, 2],
                rope3d_table(frames, gh, gw, cfg.head_dim, cfg.rope_theta),
            ),
            rope_action: g.constant_f32(
                "rope1d.action",
                &[ge.ta, half, 2],
                rope1d_table(ge.ta, cfg.head_dim, cfg.rope_theta),
            ),
            rope_vl: g.constant_f32(
                "rope1d.vl",
                &[n, half, 2],
                rope1d_table(n, cfg.head_dim, cfg.rope_theta),
            ),
            vl_cache: if ge.vl_per_step {
                Vec::new()
            } else {
                caches(g, "cache.vl", layers, b * n, hd)?
            },
            cond_cache: if ge.full {
                Vec::new()
            } else {
                caches(g, "cache.condition", layers, b * ge.tc, hd)?
            },
            text_cache: if ge.lt > 0 {
                caches(g, "cache.text", layers, b * ge.lt, hd)?
            } else {
                Vec::new()
            },
            tiles_joint: tiles(g, "joint", lay.joint_caps()),
            tiles_vl: (!ge.vl_per_step).then(|| tiles(g, "vl", lay.vl_caps())),
            tiles_cond: (!ge.full).then(|| tiles(g, "cond", lay.cond_caps())),
            tiles_cross: (ge.lt > 0).then(|| tiles(g, "cross", lay.cross_caps(ge.tv))),
            tiles_cross_cond: (ge.lt > 0 && !ge.full)
                .then(|| tiles(g, "cross.cond", lay.cross_caps(ge.tc))),
            subtask: cfg.subtask.as_ref().map(|c| SubtaskBufs::declare(g, c, ge)),
        })
    }
}

impl Temps {
    /// The temporaries of a plan; `act` is the storage of the activations
    /// only GEMMs read (the attention outputs and the FFN hidden rows): f16
    /// on the matrix units, where the GEMM rounds its input to f16 anyway.
    pub fn declare(g: &mut Graph, cfg: &Config, lay: &JointLayout, act: Dtype) -> Temps {
        let (ge, f32_) = (&lay.g, Dtype::F32);
        let (b, n, hd) = (ge.b, ge.n, ge.hd);
        let (dv, da, cpp) = (cfg.video.dim, cfg.action.dim, cfg.patch_features());
        let (rows_v, rows_a) = (lay.video_rows(), lay.action_rows());
        let big_v = rows_v.max(b * ge.tc);
        let rows_t = ge.timestep_rows;
        Temps {
            h_video: g.temp("h.video", &[big_v, dv], f32_),
            h_action: g.temp("h.action", &[rows_a, da], f32_),
            qkv_video: g.temp("qkv.video", &[rows_v, 3 * hd], f32_),
            qkv_action: g.temp("qkv.action", &[rows_a, 3 * hd], f32_),
            q_condition: g.temp("q.condition", &[b * ge.tc, hd], f32_),
            attn_out: g.temp("attn.out", &[lay.out_rows(), hd], act),
            ffn_video: g.temp("ffn.video", &[big_v, cfg.video.ffn_dim], act),
            ffn_action: g.temp("ffn.action", &[rows_a, cfg.action.ffn_dim], act),
            cross_q: g.temp("cross.q", &[big_v, hd], f32_),
            cross_o: g.temp("cross.out", &[big_v, hd], act),
            h_vl: g.temp("h.vl", &[b * n, cfg.vl.dim], f32_),
            q_vl: g.temp("q.vl", &[b * n, hd], f32_),
            o_vl: g.temp("attn.vl", &[b * n, hd], act),
            qkv_vl: ge
                .vl_per_step
                .then(|| g.temp("qkv.vl", &[b * n, 3 * hd], f32_)),
            tokens: g.temp("tokens", &[b * ge.tf.max(ge.tc), cpp], f32_),
            head_video: g.temp("head.video", &[b * ge.tf, cpp], f32_),
            time_emb: g.temp(
                "time.emb",
                &[rows_t, cfg.video.freq_dim.max(cfg.action.freq_dim)],
                f32_,
            ),
            time_hidden: g.temp("time.hidden", &[rows_t, dv.max(da)], f32_),
            time_silu: g.temp("time.silu", &[rows_t, dv.max(da)], f32_),
            text_hidden: g.temp("text.hidden", &[b * ge.lt.max(1), dv], f32_),
            text_embedded: g.temp("text.embedded", &[b * ge.lt.max(1), dv], f32_),
            phase_mean: g.temp("phase.mean", &[b, da], f32_),
            phase_hidden: g.temp("phase.hidden", &[b, cfg.action.phase_head_dim.max(1)], f32_),
        }
    }
}

impl Fwd {
    fn geom(&self) -> &Geom {
        &self.layout.g
    }

    /// A modulated LayerNorm of `m` rows of `x` into `y`.
    pub fn modulated_ln(&self, label: &str, x: &Val, y: &Val, md: Modulation, m: usize) -> Norm {
        Norm::modulated(label, x, y, md).rows(m).eps(self.eps)
    }

    /// K and V of `m` rows of `x` into a cache `[rows, 2 HD]` (K then V):
    /// one GEMM `kv` where the weights are one buffer, else `k` and `v`.
    pub fn kv_gemms(
        &self,
        g: &mut Graph,
        x: &Val,
        (k, v, kv): (&Linear, &Linear, Option<&Linear>),
        cache: &Val,
        m: usize,
    ) -> Result<()> {
        let [kc, vc] = self.layout.cache_cols();
        let rows = self.layout.cache_rows();
        match kv {
            Some(kv) => {
                g.op(linear("kv", x, kv, &cache.cols(kc)?, m).y_rows(rows));
            }
            None => {
                g.op(linear("k", x, k, &cache.cols(kc)?, m).y_rows(rows));
                g.op(linear("v", x, v, &cache.cols(vc)?, m).y_rows(rows));
            }
        }
        Ok(())
    }

    /// A per-head q/k RMS norm of `m` rows laid out by `rows` (RoPE set with `.rope`).
    pub fn qk_norm(&self, label: &str, x: &Val, w: &Val, m: usize, rows: RowMap) -> QkNorm {
        QkNorm::new(label, x, w, self.heads, self.head_dim)
            .rows(m, rows)
            .eps(self.eps)
    }

    /// An attention launch over tile lists `tiles` into `out` (inputs set with `.input`).
    pub fn attention(&self, label: &str, out: &Val, tiles: &Tiles) -> Attention {
        Attention::new(label, self.heads, self.head_dim, out, tiles)
    }

    fn patch_geometry(&self, frames: usize) -> PatchGeometry {
        let v = &self.cfg.video;
        PatchGeometry {
            batch: self.geom().b,
            chans: v.latent_channels,
            frames,
            height: v.latent_height,
            width: v.latent_width,
            patch: v.patch,
        }
    }

    /// Record the whole call into sections (see the module docs).
    pub fn record(&self, g: &mut Graph) -> Result<Vec<Attention>> {
        let (b, w) = (&self.b, &self.w);
        g.section("time");
        g.scope("video", |g| {
            self.time_embedding(g, &b.time_video, &w.video.time)
        })?;
        g.scope("action", |g| {
            self.time_embedding(g, &b.time_action, &w.action.time)
        })?;
        g.section("template");
        g.scope("action", |g| self.action_template(g))?;
        g.section("vl");
        g.scope("vl", |g| self.vl_stream(g))?;
        g.section("text");
        g.scope("video", |g| self.text_context(g))?;
        g.section("condition");
        self.condition_frame(g)?;
        g.section("step");
        self.step_inputs(g)?;
        let joint = self.blocks(g)?;
        self.heads(g)?;
        g.section("tail");
        g.scope("action.phase_head", |g| self.phase_head(g))?;
        g.scope("subtask", |g| self.subtask(g))?;
        g.scope("check", |g| self.output_checks(g))?;
        Ok(joint)
    }

    /// A stream's `e = L2(SiLU(L0(sinusoid(t))))` and `e0 = P(SiLU(e))` for
    /// every timestep row (the sinusoid and the SiLU labelled by the stream).
    pub fn time_embedding(&self, g: &mut Graph, tb: &TimeBufs, w: &TimeWeights) -> Result<()> {
        let (rows, t) = (self.geom().timestep_rows, &self.t);
        let emb = t.time_emb.slice(0, &[rows, tb.freq_dim])?;
        let hid = t.time_hidden.slice(0, &[rows, tb.dim])?;
        let sil = t.time_silu.slice(0, &[rows, tb.dim])?;
        g.op(TimeEmbed::new(HERE, &tb.times, &tb.freqs, &emb));
        g.op(linear("time_embedding.0", &emb, &w.embedding_0, &hid, rows).act(Activation::Silu));
        g.op(linear(
            "time_embedding.2",
            &hid,
            &w.embedding_2,
            &tb.e,
            rows,
        ));
        g.op(Silu::new(HERE, &tb.e, &sil));
        g.op(linear(
            "time_projection.1",
            &sil,
            &w.projection,
            &tb.e0,
            rows,
        ));
        Ok(())
    }

    /// The action tokens that do not change per step: state token, registers.
    pub fn action_template(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, w) = (self.geom(), &self.b, &self.w.action);
        let da = self.cfg.action.dim;
        g.op(linear(
            "state_embedding",
            &b.state,
            &w.state_embedding,
            &b.xa_template,
            ge.b,
        )
        .y_rows(RowMap::grouped(da, 1, ge.ta, 0)));
        if let Some(reg) = &w.registers {
            let r = self.cfg.action.registers;
            g.op(
                CopyRows::new("registers", reg, &b.xa_template, ge.b * r, da)
                    .src_rows(RowMap::grouped(da, r, 0, 0))
                    .dst_rows(RowMap::grouped(da, r, ge.ta, 1 + ge.chunk)),
            );
        }
        Ok(())
    }

    /// VL stream (asymmetric mask): `x_l = q[map[0]]` (l = 0) or
    /// `(q[map[l]] + z_{l-1}) / 2`, then block l. Under the bidirectional
    /// mask the VL rows run inside every step's blocks instead
    /// ([`Fwd::vl_rows_in`]).
    pub fn vl_stream(&self, g: &mut Graph) -> Result<()> {
        if self.geom().vl_per_step {
            return Ok(());
        }
        for (l, (w, kv)) in self.w.vl.iter().zip(&self.b.vl_cache).enumerate() {
            self.vl_input(g, l)?;
            let last = l + 1 == self.cfg.layers;
            g.scope(("blocks", l), |g| self.vl_block(g, w, kv, l, last))?;
        }
        Ok(())
    }

    /// The VL stream's input to block `l`, into `z.vl`: `x_0 = q[map[0]]`,
    /// else `(q[map[l]] + z_{l-1}) / 2`.
    fn vl_input(&self, g: &mut Graph, l: usize) -> Result<()> {
        let (ge, b) = (self.geom(), &self.b);
        let (m, dvl) = (ge.b * ge.n, self.cfg.vl.dim);
        let q_src = b
            .vl_hidden
            .slice(self.cfg.vl.layer_map[l] * m * dvl, &[m, dvl])?;
        if l == 0 {
            g.op(CopyRows::new("x0", &q_src, &b.zvl, m, dvl));
        } else {
            g.op(Axpby::new("x", 0.5, &q_src, 0.5, &b.zvl, &b.zvl));
        }
        Ok(())
    }

    /// The VL rows' RoPE (none in every preset).
    fn vl_rope(&self) -> Option<RopeTable> {
        match self.cfg.vl.rope {
            VlRope::None => None,
            VlRope::OneD => Some(RopeTable {
                table: self.b.rope_vl.clone(),
                pos_offset: 0,
                tokens_per_sample: self.geom().n,
            }),
        }
    }

    /// VL block (once per call): `h = RMS(x)`; Q, K, V; norms; VL attention
    /// (with its telemetry); `z = x + O(attn)`, but in the `last` block,
    /// whose output only a subtask decoder reads.
    fn vl_block(
        &self,
        g: &mut Graph,
        w: &VlBlockWeights,
        kv: &Val,
        l: usize,
        last: bool,
    ) -> Result<()> {
        let (ge, b, t) = (self.geom(), &self.b, &self.t);
        let (m, rope) = (ge.b * ge.n, self.vl_rope());
        let (Some(tiles), Some(tel)) = (&b.tiles_vl, &b.telemetry_vl) else {
            return Ok(());
        };
        g.op(Norm::rms("norm", &b.zvl, &t.h_vl, &w.norm)
            .rows(m)
            .eps(self.eps));
        g.op(linear("self_attn.q", &t.h_vl, &w.q, &t.q_vl, m));
        let kv_weights = (&w.k, &w.v, w.kv.as_ref());
        g.scope("self_attn", |g| {
            self.kv_gemms(g, &t.h_vl, kv_weights, kv, m)
        })?;
        let q_rows = RowMap::dense(ge.hd);
        g.op(self
            .qk_norm("norm_q", &t.q_vl, &w.norm_q, m, q_rows)
            .rope(rope.as_ref()));
        let kv_rows = self.layout.cache_rows();
        g.op(self
            .qk_norm("norm_k", kv, &w.norm_k, m, kv_rows)
            .rope(rope.as_ref()));
        let tel = self.once_telemetry(tel, l, self.layout.vl_caps().q);
        g.op(self
            .attention("attn", &t.o_vl, tiles)
            .input(0, Some(&t.q_vl))
            .input(input::VL, Some(kv))
            .telemetry(tel, &b.cur_step));
        if !last || self.cfg.subtask.is_some() {
            g.op(Gemm::new("o", &t.o_vl, &w.o, &b.zvl).rows(m).residual());
        }
        Ok(())
    }

    /// The telemetry slots of block `l` of a once-per-call pass with
    /// `tiles` query tiles (the same slots whatever the step).
    fn once_telemetry(&self, buffer: &Val, l: usize, tiles: usize) -> Telemetry {
        Telemetry {
            buffer: buffer.clone(),
            base: l * tiles * self.heads * 5,
            step_stride: 0,
        }
    }

    /// The VL rows' pre-attention half in block `l` of a step (bidirectional
    /// mask): the block's input, `h = RMS(x)`, Q, K, V into the fused rows
    /// `qkv`, q/k norms (+ RoPE).
    pub fn vl_rows_in(&self, g: &mut Graph, w: &VlBlockWeights, qkv: &Val, l: usize) -> Result<()> {
        let (ge, b, t, lay) = (self.geom(), &self.b, &self.t, &self.layout);
        let (m, rope, rows) = (ge.b * ge.n, self.vl_rope(), lay.fused_rows());
        let [qc, kc, vc] = lay.fused_cols();
        self.vl_input(g, l)?;
        g.op(Norm::rms("norm", &b.zvl, &t.h_vl, &w.norm)
            .rows(m)
            .eps(self.eps));
        g.scope("self_attn", |g| {
            g.op(linear("q", &t.h_vl, &w.q, &qkv.cols(qc)?, m).y_rows(rows));
            match &w.kv {
                Some(kv) => g.op(linear("kv", &t.h_vl, kv, &qkv.cols(kc)?, m).y_rows(rows)),
                None => {
                    g.op(linear("k", &t.h_vl, &w.k, &qkv.cols(kc)?, m).y_rows(rows));
                    g.op(linear("v", &t.h_vl, &w.v, &qkv.cols(vc)?, m).y_rows(rows))
                }
            };
            Ok(())
        })?;
        g.op(self
            .qk_norm("norm_qk", qkv, &w.norm_q, m, rows)
            .rope(rope.as_ref())
            .second(&qkv.cols(kc)?, &w.norm_k));
        Ok(())
    }

    /// The VL rows' residual in block `l` of a step (bidirectional mask):
    /// `z = x + O(attn)`, but in the last block, whose output only a subtask
    /// decoder reads (that of the last step).
    pub fn vl_rows_out(&self, g: &mut Graph, w: &VlBlockWeights, l: usize) -> Result<()> {
        let (ge, lay) = (self.geom(), &self.layout);
        if l + 1 == self.cfg.layers && self.cfg.subtask.is_none() {
            return Ok(());
        }
        let m = ge.b * ge.n;
        let attn = self.t.attn_out.slice(lay.vl_out_offset(), &[m, ge.hd])?;
        g.op(Gemm::new("self_attn.o", &attn, &w.o, &self.b.zvl)
            .rows(m)
            .residual());
        Ok(())
    }

    /// Text context K/V of every block (cross-attention models), in the
    /// video stream's scope.
    pub fn text_context(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, t) = (self.geom(), &self.b, &self.t);
        let (Some(text), Some((w0, w2))) = (&b.text, &self.w.video.text_embedding) else {
            return Ok(());
        };
        let m = ge.b * ge.lt;
        g.op(linear("text_embedding.0", text, w0, &t.text_hidden, m).act(Activation::Gelu));
        g.op(linear(
            "text_embedding.2",
            &t.text_hidden,
            w2,
            &t.text_embedded,
            m,
        ));
        let kv_rows = self.layout.cache_rows();
        for (l, (blk, kv)) in self.w.video.blocks.iter().zip(&b.text_cache).enumerate() {
            let Some(w) = &blk.cross else { continue };
            let cross_kv = |g: &mut Graph| {
                let kv_weights = (&w.k, &w.v, w.kv.as_ref());
                self.kv_gemms(g, &t.text_embedded, kv_weights, kv, m)?;
                g.op(self.qk_norm("norm_k", kv, &w.norm_k, m, kv_rows));
                Ok(())
            };
            g.scope(("blocks", l), |g| g.scope("cross_attn", cross_kv))?;
        }
        Ok(())
    }

    /// The condition frame's embedding and, in isolated mode, its pass
    /// through every block at t = 0 (each block's K/V land in the cache).
    pub fn condition_frame(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, t) = (self.geom(), &self.b, &self.t);
        let (m, dv, hd) = (ge.b * ge.tc, self.cfg.video.dim, ge.hd);
        let geometry = self.patch_geometry(self.cfg.video.cond_frames);
        g.op(Patch::patchify(
            "condition",
            &b.cond_latent,
            geometry,
            &t.tokens,
        ));
        g.op(linear(
            "video.patch_embedding(condition)",
            &t.tokens,
            &self.w.video.patch_embedding,
            &b.xc0,
            m,
        ));
        let (Some(xc), Some(tiles)) = (&b.x_condition, &b.tiles_cond) else {
            return Ok(()); // full mode: the condition rows join every step
        };
        // Its own residual buffer, so that xc0 stays the embedded condition.
        g.op(CopyRows::new("x.condition", &b.xc0, xc, m, dv));
        let [kc, vc] = self.layout.cache_cols();
        let attn_out = t.attn_out.slice(0, &[m, hd])?;
        // The condition rows of block l, its K/V going to that block's cache.
        let rows = |kv: &Val| -> Result<StreamRows> {
            Ok(StreamRows {
                stream: "video",
                x: xc.clone(),
                h: t.h_video.clone(),
                ffn: t.ffn_video.clone(),
                m,
                dim: dv,
                ffn_dim: self.cfg.video.ffn_dim,
                e0: b.time_video.e0.clone(),
                timestep: b.timestep_zero.clone(),
                qkv: QkvOut {
                    q: t.q_condition.clone(),
                    q_rows: RowMap::dense(hd),
                    k: kv.cols(kc)?,
                    v: kv.cols(vc)?,
                    kv_rows: self.layout.cache_rows(),
                },
                rope: Some(RopeTable {
                    table: b.rope_video.clone(),
                    pos_offset: 0,
                    tokens_per_sample: ge.tc,
                }),
                attn_out: attn_out.clone(),
                cross: b.tiles_cross_cond.clone().map(|c| (c, ge.tc)),
            })
        };
        let tel_buffer = b.telemetry_cond.as_ref();
        for (l, (w, kv)) in self.w.video.blocks.iter().zip(&b.cond_cache).enumerate() {
            let s = rows(kv)?;
            s.in_block(g, l, |g| {
                self.attention_in(g, &s, w)?;
                let mut attn = self
                    .attention("attn(condition)", &s.attn_out, tiles)
                    .input(0, Some(&t.q_condition))
                    .input(input::CONDITION, Some(kv));
                if let Some(buffer) = tel_buffer {
                    let tel = self.once_telemetry(buffer, l, self.layout.cond_caps().q);
                    attn = attn.telemetry(tel, &b.cur_step);
                }
                g.op(attn);
                if l + 1 == self.cfg.layers {
                    return Ok(()); // the last block's output is never read
                }
                self.attention_out(g, &s, w, l)
            })?;
        }
        Ok(())
    }
}

impl Fwd {
    /// Video rows of the per-step pass (future, plus condition in full mode).
    fn video_rows(&self) -> Result<StreamRows> {
        let (ge, b, t, lay) = (self.geom(), &self.b, &self.t, &self.layout);
        let [_, kc, vc] = lay.fused_cols();
        Ok(StreamRows {
            stream: "video",
            x: b.xv.clone(),
            h: t.h_video.clone(),
            ffn: t.ffn_video.clone(),
            m: lay.video_rows(),
            dim: self.cfg.video.dim,
            ffn_dim: self.cfg.video.ffn_dim,
            e0: b.time_video.cur_e0.clone(),
            timestep: b.timestep_video.clone(),
            qkv: QkvOut {
                q: t.qkv_video.clone(),
                q_rows: lay.fused_rows(),
                k: t.qkv_video.cols(kc)?,
                v: t.qkv_video.cols(vc)?,
                kv_rows: lay.fused_rows(),
            },
            rope: Some(RopeTable {
                table: b.rope_video.clone(),
                pos_offset: if ge.full { 0 } else { ge.tc },
                tokens_per_sample: ge.tv,
            }),
            attn_out: t.attn_out.slice(0, &[lay.video_rows(), ge.hd])?,
            cross: b.tiles_cross.clone().map(|c| (c, ge.tv)),
        })
    }

    /// Action rows of the per-step pass (state, chunk, registers).
    fn action_rows(&self) -> Result<StreamRows> {
        let (ge, b, t, lay) = (self.geom(), &self.b, &self.t, &self.layout);
        let [_, kc, vc] = lay.fused_cols();
        let rope = match self.cfg.action.rope {
            ActionRope::OneD => Some(RopeTable {
                table: b.rope_action.clone(),
                pos_offset: 0,
                tokens_per_sample: ge.ta,
            }),
            ActionRope::None => None,
        };
        Ok(StreamRows {
            stream: "action",
            x: b.xa.clone(),
            h: t.h_action.clone(),
            ffn: t.ffn_action.clone(),
            m: lay.action_rows(),
            dim: self.cfg.action.dim,
            ffn_dim: self.cfg.action.ffn_dim,
            e0: b.time_action.cur_e0.clone(),
            timestep: b.timestep_action.clone(),
            qkv: QkvOut {
                q: t.qkv_action.clone(),
                q_rows: lay.fused_rows(),
                k: t.qkv_action.cols(kc)?,
                v: t.qkv_action.cols(vc)?,
                kv_rows: lay.fused_rows(),
            },
            rope,
            attn_out: t
                .attn_out
                .slice(lay.action_out_offset(), &[lay.action_rows(), ge.hd])?,
            cross: None,
        })
    }

    /// Stream inputs of a step: future tokens from the current latent (and,
    /// full mode, the embedded condition rows); the action template, then
    /// the chunk tokens from the noisy chunk.
    pub fn step_inputs(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, t, w) = (self.geom(), &self.b, &self.t, &self.w);
        let (dv, da) = (self.cfg.video.dim, self.cfg.action.dim);
        let geometry = self.patch_geometry(self.cfg.video.future_frames);
        g.op(Patch::patchify("future", &b.x_video, geometry, &t.tokens));
        let (embedding, m) = (&w.video.patch_embedding, ge.b * ge.tf);
        g.op(linear(
            "video.patch_embedding(future)",
            &t.tokens,
            embedding,
            &b.xv,
            m,
        )
        .y_rows(self.future_rows()));
        if ge.full {
            g.op(
                CopyRows::new("x.video(condition)", &b.xc0, &b.xv, ge.b * ge.tc, dv)
                    .dst_rows(RowMap::grouped(dv, ge.tc, ge.tv, 0)),
            );
        }
        g.op(CopyRows::new(
            "x.action",
            &b.xa_template,
            &b.xa,
            ge.b * ge.ta,
            da,
        ));
        let (embedding, m) = (&w.action.action_embedding, ge.b * ge.chunk);
        g.op(
            linear("action.action_embedding", &b.x_action, embedding, &b.xa, m)
                .y_rows(self.chunk_rows()),
        );
        Ok(())
    }

    /// Future rows within the per-step video rows.
    fn future_rows(&self) -> RowMap {
        let ge = self.geom();
        RowMap::grouped(self.cfg.video.dim, ge.tf, ge.tv, ge.f0)
    }

    /// Chunk rows within the action rows.
    fn chunk_rows(&self) -> RowMap {
        let ge = self.geom();
        RowMap::grouped(self.cfg.action.dim, ge.chunk, ge.ta, 1)
    }

    /// Every block of a step; returns each block's joint attention.
    pub fn blocks(&self, g: &mut Graph) -> Result<Vec<Attention>> {
        let (video, action) = (self.video_rows()?, self.action_rows()?);
        (0..self.cfg.layers)
            .map(|l| {
                let joint = self.block(g, &video, &action, l)?;
                if self.check_activations {
                    g.scope(("check.blocks", l), |g| self.check_streams(g, l))?;
                }
                Ok(joint)
            })
            .collect()
    }

    /// Debug checks after block `l`: each sample's video and action residual
    /// rows; a non-finite sample's slot keeps the smallest `step * 2 layers +
    /// 2 l + stream` (video 0, action 1), so the first (step, block, stream).
    fn check_streams(&self, g: &mut Graph, l: usize) -> Result<()> {
        let (ge, b) = (self.geom(), &self.b);
        let slots = b.checks.slice(3 * ge.b, &[ge.b])?;
        let streams = [
            ("video", &b.xv, ge.tv * self.cfg.video.dim),
            ("action", &b.xa, ge.ta * self.cfg.action.dim),
        ];
        let step_mul = (2 * self.cfg.layers) as u32;
        for (s, (name, x, n)) in streams.into_iter().enumerate() {
            let code = (2 * l + s) as u32;
            g.op(CheckFinite::new(name, x, ge.b, n, &slots).first(&b.cur_step, step_mul, code));
        }
        Ok(())
    }

    /// The call's output checks: per sample, the count of non-finite values
    /// of the final chunk, future latent and (with a phase head) phase.
    pub fn output_checks(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, cfg) = (self.geom(), &self.b, &self.cfg);
        let mut outputs = vec![
            ("action", &b.x_action, cfg.chunk_len()),
            ("video.future_latent", &b.x_video, cfg.future_latent_len()),
        ];
        if self.w.action.phase_head.is_some() {
            outputs.push(("phase", &b.phase, 1));
        }
        for (i, (name, x, n)) in outputs.into_iter().enumerate() {
            let flags = b.checks.slice(i * ge.b, &[ge.b])?;
            g.op(CheckFinite::new(name, x, ge.b, n, &flags));
        }
        Ok(())
    }

    /// A head: `v = Lin(LN(x)(1 + scale) + shift)` with `(shift, scale) =
    /// head.modulation + e`, on `m` rows of `x` laid out by `x_rows`.
    #[allow(clippy::too_many_arguments)]
    fn head(
        &self,
        g: &mut Graph,
        (x, x_rows, m): (&Val, RowMap, usize),
        h: &Val,
        e: &Val,
        timestep: &Val,
        w: &HeadWeights,
        out: &Val,
    ) -> Result<()> {
        let md = Modulation::head(&w.modulation, e, timestep, x.dim_from_end(0));
        g.op(Norm::modulated("norm", x, h, md)
            .rows(m)
            .x_rows(x_rows)
            .eps(self.eps));
        g.op(linear("head", h, &w.head, out, m));
        Ok(())
    }

    /// The two heads: video on the future rows (unpatchified into the
    /// latent layout), action on the chunk rows.
    pub fn heads(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, t, w) = (self.geom(), &self.b, &self.t, &self.w);
        let (tv, ta) = (&b.time_video, &b.time_action);
        let geometry = self.patch_geometry(self.cfg.video.future_frames);
        let future = (&b.xv, self.future_rows(), ge.b * ge.tf);
        g.scope("video", |g| {
            let (e, timestep) = (&tv.cur_e, &b.timestep_future);
            let (h, out) = (&t.h_video, &t.head_video);
            g.scope("head", |g| {
                self.head(g, future, h, e, timestep, &w.video.head, out)
            })?;
            g.op(Patch::unpatchify("head", out, geometry, &b.v_video));
            Ok(())
        })?;
        // Its rows [B chunk, action_dim] are v_action's layout: written in place.
        let chunk = (&b.xa, self.chunk_rows(), ge.b * ge.chunk);
        let (e, timestep) = (&ta.cur_e, &b.timestep_chunk);
        let (h, out) = (&t.h_action, &b.v_action);
        g.scope("action.head", |g| {
            self.head(g, chunk, h, e, timestep, &w.action.head, out)
        })
    }

    /// Phase head on the last step's action stream: `L2(SiLU(L0(mean(x))))`.
    pub fn phase_head(&self, g: &mut Graph) -> Result<()> {
        let (ge, b, t) = (self.geom(), &self.b, &self.t);
        let Some((w0, w2)) = &self.w.action.phase_head else {
            return Ok(());
        };
        g.op(MeanRows::new("mean", &b.xa, &t.phase_mean));
        g.op(linear("0", &t.phase_mean, w0, &t.phase_hidden, ge.b).act(Activation::Silu));
        g.op(linear("2", &t.phase_hidden, w2, &b.phase, ge.b));
        Ok(())
    }
}
