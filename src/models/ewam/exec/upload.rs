//! What the host writes before each call.

use ewam_kernels::attention::{TileList, KT, QT};
use ewam_kernels::embed::time_pieces;
use ewam_kernels::flow::rtc_soft_mask;
use ewam_kernels::{Error, Gpu, Result};

use super::super::layout::CallTiles;
use super::super::plan::Plan;
use super::hidden_mask;
use crate::context::Context;
use crate::graph::Tiles;
use crate::models::ewam::call::CallOptions;
use crate::models::ewam::flow::{sigmas, timestep, RtcMode};
use crate::models::ewam::io::Inputs;

impl Plan {
    /// Write the inputs (the VL hidden states only when `vl_hidden`: a
    /// front end writes them otherwise) and every per-call table.
    /// Returns the call's tile lists (the telemetry readback names each
    /// tile's sample and stream from them).
    pub(super) fn upload(
        &self,
        ctx: &Context,
        inp: &Inputs,
        call: &CallOptions,
        vl_hidden: bool,
    ) -> Result<CallTiles> {
        if vl_hidden {
            if inp.vl_hidden.is_empty() {
                return Err(Error::arg(
                    "plan",
                    "vl.hidden",
                    "the inputs hold no VL hidden states and no front end computes them",
                ));
            }
            self.upload_vl_hidden(ctx, inp)?;
        }
        self.upload_inputs(ctx, inp, call)?;
        self.upload_timesteps(ctx, call)?;
        let tiles = self.upload_tiles(ctx, inp)?;
        self.upload_hide_masks(ctx, call);
        self.upload_subtask(ctx, inp)?;
        self.reset_checks(ctx)?;
        Ok(tiles)
    }

    /// The subtask decoder's memory rows of each sample: its action tokens
    /// and valid VL tokens (models with a decoder).
    fn upload_subtask(&self, ctx: &Context, inp: &Inputs) -> Result<()> {
        let Some(s) = &self.bufs.subtask else {
            return Ok(());
        };
        let ta = self.geom().ta;
        let ranges: Vec<u32> = (0..self.geom().b)
            .flat_map(|b| [(b * s.m) as u32, (b * s.m + ta + inp.vl_lengths[b]) as u32])
            .collect();
        ctx.write_bytes(&self.t(&s.mem_ranges)?, bytemuck::cast_slice(&ranges))
    }

    /// Inputs, RTC tables and the timestep row of every token.
    /// vl.hidden [B, S, N, D] -> [S, B, N, D].
    fn upload_vl_hidden(&self, ctx: &Context, inp: &Inputs) -> Result<()> {
        let cfg = &self.cfg;
        let g = self.geom();
        let (s_l, n, dvl) = (cfg.vl.source_layers, g.n, cfg.vl.dim);
        let per = n * dvl;
        let mut vl = vec![0.0f32; inp.vl_hidden.len()];
        for bi in 0..g.b {
            for l in 0..s_l {
                vl[(l * g.b + bi) * per..][..per]
                    .copy_from_slice(&inp.vl_hidden[(bi * s_l + l) * per..][..per]);
            }
        }
        ctx.write_bytes(&self.t(&self.bufs.vl_hidden)?, bytemuck::cast_slice(&vl))
    }

    fn upload_inputs(&self, ctx: &Context, inp: &Inputs, call: &CallOptions) -> Result<()> {
        let cfg = &self.cfg;
        let g = self.geom();
        let b = &self.bufs;
        let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
        ctx.write_bytes(&self.t(&b.cond_latent)?, &f32s(&inp.cond_latent))?;
        ctx.write_bytes(&self.t(&b.state)?, &f32s(&inp.state))?;
        if let Some(t) = &b.text {
            ctx.write_bytes(&self.t(t)?, &f32s(&inp.text_context))?;
        }
        ctx.write_bytes(&self.t(&b.x_video)?, &f32s(&inp.video_noise))?;

        // Action chunk, RTC inputs and per-row timestep rows.
        let (chunk, adim) = (g.chunk, cfg.action.action_dim);
        let mut x_a = inp.action_noise.clone();
        let mut delay = vec![0u32; g.b];
        let mut prefix = vec![0.0f32; g.b * chunk * adim];
        let mut weights = vec![0.0f32; g.b * chunk];
        if let (Some(r), Some(ri)) = (&call.rtc, &inp.rtc) {
            prefix.copy_from_slice(&ri.prefix);
            for bi in 0..g.b {
                let d = ri.delay[bi].min(chunk);
                delay[bi] = d as u32;
                weights[bi * chunk..][..chunk].copy_from_slice(&rtc_soft_mask(chunk, r.horizon, d));
                if r.mode == RtcMode::Inpaint {
                    // x[:d] = Y[:d] before the first step (the flow step re-pins after each).
                    let o = bi * chunk * adim;
                    x_a[o..o + d * adim].copy_from_slice(&ri.prefix[o..o + d * adim]);
                }
            }
        }
        ctx.write_bytes(&self.t(&b.x_action)?, &f32s(&x_a))?;
        ctx.write_bytes(&self.t(&b.rtc_prefix)?, &f32s(&prefix))?;
        ctx.write_bytes(&self.t(&b.rtc_delay)?, bytemuck::cast_slice(&delay))?;
        ctx.write_bytes(&self.t(&b.rtc_weights)?, &f32s(&weights))?;
        let inpaint = call.rtc.is_some_and(|r| r.mode == RtcMode::Inpaint);
        let pinned = |bi: usize, i: usize| inpaint && i < delay[bi] as usize;
        let mut sv = Vec::with_capacity(g.b * g.tv);
        for _ in 0..g.b {
            sv.extend((0..g.tv).map(|i| u32::from(i >= g.f0)));
        }
        let mut sa = Vec::with_capacity(g.b * g.ta);
        let mut sc = Vec::with_capacity(g.b * chunk);
        for bi in 0..g.b {
            // Token 0 is the state, 1..=chunk the chunk, then registers.
            sa.extend((0..g.ta).map(|i| u32::from(!(i >= 1 && i <= chunk && pinned(bi, i - 1)))));
            sc.extend((0..chunk).map(|i| u32::from(!pinned(bi, i))));
        }
        ctx.write_bytes(&self.t(&b.timestep_video)?, bytemuck::cast_slice(&sv))?;
        ctx.write_bytes(&self.t(&b.timestep_action)?, bytemuck::cast_slice(&sa))?;
        ctx.write_bytes(&self.t(&b.timestep_chunk)?, bytemuck::cast_slice(&sc))?;

        Ok(())
    }

    /// Timestep rows `[0, t_0, .., t_{N-1}]` (padded), sigmas and step indices.
    fn upload_timesteps(&self, ctx: &Context, call: &CallOptions) -> Result<()> {
        let (cfg, g, b) = (&self.cfg, self.geom(), &self.bufs);
        let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
        let sig_v = sigmas(call.steps, cfg.video.shift);
        let sig_a = sigmas(call.steps, cfg.action.shift);
        for (tb, sig) in [(&b.time_video, &sig_v), (&b.time_action, &sig_a)] {
            let mut t = vec![0.0f64; g.timestep_rows];
            for j in 0..call.steps {
                t[1 + j] = timestep(sig[j]);
            }
            ctx.write_bytes(&self.t(&tb.times)?, &f32s(&time_pieces(&t)))?;
        }
        let mut table = vec![0.0f32; self.shape.max_steps * 4];
        for j in 0..call.steps {
            table[j * 4..][..4].copy_from_slice(&[
                sig_v[j] as f32,
                sig_v[j + 1] as f32,
                sig_a[j] as f32,
                sig_a[j + 1] as f32,
            ]);
        }
        ctx.write_bytes(&self.t(&b.sigmas_all)?, &f32s(&table))?;
        let idx: Vec<u32> = (0..self.shape.max_steps as u32).collect();
        ctx.write_bytes(&self.t(&b.steps_all)?, bytemuck::cast_slice(&idx))?;
        Ok(())
    }

    /// Write a tile list into its buffers, zero-padding unused query tiles.
    fn write_tiles(&self, ctx: &Context, tb: &Tiles, tl: &TileList, what: &str) -> Result<()> {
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
        ctx.write_bytes(&self.t(&tb.qt)?, bytemuck::cast_slice(&q))?;
        if !tl.ktiles.is_empty() {
            ctx.write_bytes(&self.t(&tb.kt)?, bytemuck::cast_slice(&tl.ktiles))?;
        }
        Ok(())
    }

    /// The attention tile lists of this call (they depend on the VL lengths
    /// and image masks).
    fn upload_tiles(&self, ctx: &Context, inp: &Inputs) -> Result<CallTiles> {
        let b = &self.bufs;
        let tl = self.tile_lists(inp)?;
        if tl.joint.tel_segment.len() > self.telemetry_tiles() {
            return Err(Error::Internal(format!(
                "{} telemetry tiles, plan has {}",
                tl.joint.tel_segment.len(),
                self.telemetry_tiles()
            )));
        }
        self.write_tiles(ctx, &b.tiles_joint, &tl.joint, "joint")?;
        for (tb, t, what) in [
            (&b.tiles_vl, &tl.vl, "vl"),
            (&b.tiles_cond, &tl.cond, "condition"),
        ] {
            if let (Some(tb), Some(t)) = (tb, t) {
                self.write_tiles(ctx, tb, t, what)?;
            }
        }
        for (tb, t) in [
            (&b.tiles_cross, &tl.cross),
            (&b.tiles_cross_cond, &tl.cross_cond),
        ] {
            if let (Some(tb), Some(t)) = (tb, t) {
                self.write_tiles(ctx, tb, t, "cross")?;
            }
        }
        Ok(tl)
    }

    /// The attention tile lists a call on `inputs` uses.
    pub fn tile_lists(&self, inputs: &Inputs) -> Result<CallTiles> {
        let masks: Vec<Vec<bool>> = (0..self.shape.batch)
            .map(|bi| inputs.image_mask_of(bi).iter().map(|&m| m == 1).collect())
            .collect();
        self.layout.tile_lists(&inputs.vl_lengths, &masks)
    }

    /// Interventions: the hide mask of every block's joint attention.
    fn upload_hide_masks(&self, ctx: &Context, call: &CallOptions) {
        for j in &self.joint {
            let mask = hidden_mask(&call.interventions, j.layer);
            self.step[j.index].rewrite_params(ctx.queue(), &j.params.with_hide_mask(mask));
        }
    }
}
