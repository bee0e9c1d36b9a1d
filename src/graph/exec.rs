//! One policy call on a [`Plan`]: upload the call's inputs and tables,
//! record every step into one command buffer, submit once, read back.
//!
//! Per call the host writes: the inputs (VL hidden states transposed to
//! layer-major, latents, state, text, RTC prefix/delay/soft mask), the
//! timestep pieces of every slot, the per-step sigmas and step indices, the
//! per-row timestep slots, the attention tile lists (they depend on the VL
//! lengths and image masks) and the per-block hide masks of interventions.
//! Nothing is read back until the end of the call.

use std::time::Instant;

use ewam_kernels::attention::{
    attention_gpu, joint_segments, AttentionArgs, Inject, TelemetryOut, TileList, Visibility,
};
use ewam_kernels::embed::time_pieces;
use ewam_kernels::flow::rtc_soft_mask;
use ewam_kernels::{Dispatch, Error, Gpu, Result, Tensor};

use super::plan::{joint_queries, joint_streams, write_tiles, Plan};
use crate::call::{hidden_sources, CallOptions, KvCapture, KvData, KvSource, Outputs};
use crate::context::Context;
use crate::flow::{sigmas, timestep, RtcMode};
use crate::io::Inputs;

/// Host-side timings of one call.
#[derive(Debug, Clone, Copy, Default)]
pub struct CallTiming {
    /// Writing inputs and tables.
    pub upload_ms: f64,
    /// Submit to completion (GPU work of all steps).
    pub gpu_ms: f64,
    /// Reading the outputs back.
    pub readback_ms: f64,
}

/// Per-call additions to the recorded plan: K/V capture and injection.
#[derive(Default)]
pub(crate) struct Extras {
    /// Step-list indices whose dispatch is replaced (attention with slot 4).
    overrides: std::collections::HashMap<usize, Dispatch>,
    capture: Option<CaptureRun>,
    inject_buffer: Option<Tensor>,
}

pub(crate) struct CaptureRun {
    capture: KvCapture,
    per_step: bool,
    /// `[blocks, steps, rows, ld]`
    buffer: Tensor,
    /// The per-step source (one block's rows) copied after each captured block.
    src: Tensor,
    /// (step-list index after which to copy, block index within the capture).
    after: Vec<(usize, usize)>,
    /// Call-constant sources: the captured layers' caches.
    caches: Vec<Tensor>,
    rows: usize,
    ld: usize,
    k_offset: usize,
}

/// The hide mask of block `layer` under `interventions`.
pub(crate) fn hidden_mask(interventions: &[crate::call::Intervention], layer: usize) -> u32 {
    hidden_sources(interventions, layer)
        .iter()
        .enumerate()
        .filter(|(_, &h)| h)
        .fold(0u32, |m, (i, _)| m | 1 << i)
}

/// How finely to time a call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    Off,
    /// The once-per-call pass, each step, the tail.
    Passes,
    /// Passes, plus every dispatch of the once pass and of step 0.
    Dispatches,
}

/// Where profile figures come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimingSource {
    /// GPU timestamp queries.
    Timestamps,
    /// Host clock around separate submissions (the adapter has no
    /// timestamp queries; submit overhead is included).
    HostSubmits,
}

impl TimingSource {
    pub fn describe(self) -> &'static str {
        match self {
            TimingSource::Timestamps => "GPU timestamp queries",
            TimingSource::HostSubmits => "host timing around separate submits",
        }
    }
}

/// Measured split of one call.
#[derive(Debug, Clone, Default)]
pub struct CallProfile {
    pub source: Option<TimingSource>,
    /// The once-per-call part (time embeddings, VL, text, condition).
    pub once_ms: f64,
    /// Each flow step.
    pub step_ms: Vec<f64>,
    /// The phase head.
    pub tail_ms: f64,
    /// Per-dispatch times (label, family, ms) of the once pass and step 0
    /// (`Profile::Dispatches` with timestamps inside passes only).
    pub dispatches: Vec<(String, ewam_kernels::Family, f64, bool)>,
}

impl CallProfile {
    pub fn total_ms(&self) -> f64 {
        self.once_ms + self.step_ms.iter().sum::<f64>() + self.tail_ms
    }
}

impl Plan {
    /// Check that `inputs` fit this plan.
    pub fn check_inputs(&self, inputs: &Inputs, call: &CallOptions) -> Result<()> {
        let s = &self.shape;
        let bad = |arg: &str, m: String| Err(Error::arg("plan", arg, m));
        if inputs.batch != s.batch {
            return bad(
                "batch",
                format!("inputs hold {} samples, the plan {}", inputs.batch, s.batch),
            );
        }
        if inputs.vl_tokens != s.vl_tokens {
            return bad(
                "vl.hidden",
                format!(
                    "{} tokens per sample, the plan {}",
                    inputs.vl_tokens, s.vl_tokens
                ),
            );
        }
        if inputs.text_len != s.text_len {
            return bad(
                "text.context",
                format!(
                    "{} rows per sample, the plan {}",
                    inputs.text_len, s.text_len
                ),
            );
        }
        if call.steps > s.max_steps {
            return bad(
                "--steps",
                format!(
                    "{} steps, the plan holds at most {}",
                    call.steps, s.max_steps
                ),
            );
        }
        if call.rtc.is_some() && inputs.rtc.is_none() {
            return bad(
                "--rtc",
                "needs rtc.prefix and rtc.delay in the inputs".into(),
            );
        }
        call.validate(&self.cfg)
    }

    /// Run one call: inputs must be resolved (noise present).
    pub fn run(
        &self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
    ) -> Result<(Outputs, CallTiming)> {
        self.check_inputs(inputs, call)?;
        let t0 = Instant::now();
        self.upload(ctx, inputs, call)?;
        let flow = self.flow_dispatch(ctx, call.rtc.as_ref())?;
        let extras = self.extras(ctx, call)?;
        let t1 = Instant::now();
        self.record_submit(ctx, call.steps, &flow, &extras, None)?;
        let t2 = Instant::now();
        let mut out = self.read_outputs(ctx, call)?;
        out.captured = self.read_capture(ctx, call, &extras)?;
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok((
            out,
            CallTiming {
                upload_ms: ms(t0, t1),
                gpu_ms: ms(t1, t2),
                readback_ms: ms(t2, t3),
            },
        ))
    }

    /// Run one call and measure its parts (see [`Profile`]).
    pub fn run_profiled(
        &self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
        profile: Profile,
    ) -> Result<(Outputs, CallProfile)> {
        self.check_inputs(inputs, call)?;
        self.upload(ctx, inputs, call)?;
        let flow = self.flow_dispatch(ctx, call.rtc.as_ref())?;
        let extras = self.extras(ctx, call)?;
        let features = ctx.features();
        let prof = if profile == Profile::Off {
            self.record_submit(ctx, call.steps, &flow, &extras, None)?;
            CallProfile::default()
        } else if features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            let inside = profile == Profile::Dispatches
                && features.contains(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES);
            let mut p = CallProfile::default();
            self.record_submit(ctx, call.steps, &flow, &extras, Some((&mut p, inside)))?;
            p
        } else {
            if call.capture.is_some() || call.inject.is_some() {
                return Err(Error::arg(
                    "profile",
                    "--capture/--inject",
                    "host-timed profiling runs plain calls only",
                ));
            }
            self.host_profile(ctx, call.steps, &flow)?
        };
        let mut out = self.read_outputs(ctx, call)?;
        out.captured = self.read_capture(ctx, call, &extras)?;
        Ok((out, prof))
    }

    /// Record once / steps / tail into one command buffer and submit it. With
    /// `timing`, write timestamps around every pass (and, when `inside`,
    /// around every dispatch of the once pass and step 0) and read them back.
    /// `extras` substitutes injected attention dispatches and adds the K/V
    /// capture copies (a step's pass is split after each captured block).
    fn record_submit(
        &self,
        ctx: &Context,
        steps: usize,
        flow: &Dispatch,
        extras: &Extras,
        timing: Option<(&mut CallProfile, bool)>,
    ) -> Result<()> {
        let inside = timing.as_ref().is_some_and(|t| t.1);
        let passes = steps + 2;
        let per_dispatch = if inside {
            self.once.len() + self.step.len() + 1 + 2
        } else {
            0
        };
        let count = (2 * passes + per_dispatch) as u32;
        let device = ctx.device();
        let qs = match &timing {
            Some(_) => Some(ewam_kernels::gpu::scoped(
                device,
                "timestamp queries",
                || {
                    device.create_query_set(&wgpu::QuerySetDescriptor {
                        label: Some("call timestamps"),
                        ty: wgpu::QueryType::Timestamp,
                        count,
                    })
                },
            )?),
            None => None,
        };
        // Timestamp writes of a (possibly split) pass: begin on its first
        // part, end on its last.
        let tw = |pass: usize, first: bool, last: bool| {
            qs.as_ref().map(|q| wgpu::ComputePassTimestampWrites {
                query_set: q,
                beginning_of_pass_write_index: first.then_some(2 * pass as u32),
                end_of_pass_write_index: last.then_some(2 * pass as u32 + 1),
            })
        };
        let mut next_inside = 2 * passes as u32;
        let mut stamp = |pass: &mut wgpu::ComputePass<'_>| {
            if let Some(q) = &qs {
                pass.write_timestamp(q, next_inside);
                next_inside += 1;
            }
        };
        let step_list: Vec<&Dispatch> = self
            .step
            .iter()
            .enumerate()
            .map(|(i, d)| extras.overrides.get(&i).unwrap_or(d))
            .chain(std::iter::once(flow))
            .collect();
        let mut enc = ctx.encoder("policy call");
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("once"),
                timestamp_writes: tw(0, true, true),
            });
            for d in &self.once {
                if inside {
                    stamp(&mut pass);
                }
                d.record(&mut pass);
            }
            if inside {
                stamp(&mut pass);
            }
        }
        for j in 0..steps {
            for c in &self.step_copies {
                enc.copy_buffer_to_buffer(
                    &c.src.buffer,
                    c.src.offset + c.src_base + j as u64 * c.src_step,
                    &c.dst.buffer,
                    c.dst.offset + c.dst_off,
                    c.bytes,
                );
            }
            let timed = inside && j == 0;
            let mut start = 0;
            let cuts: Vec<usize> = extras
                .capture
                .as_ref()
                .map_or(Vec::new(), |c| c.after.iter().map(|a| a.0 + 1).collect());
            for (part, &end) in cuts
                .iter()
                .chain(std::iter::once(&step_list.len()))
                .enumerate()
            {
                let first = part == 0;
                let last = end == step_list.len();
                {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("step"),
                        timestamp_writes: tw(1 + j, first, last),
                    });
                    for d in &step_list[start..end] {
                        if timed {
                            stamp(&mut pass);
                        }
                        d.record(&mut pass);
                    }
                    if timed && last {
                        stamp(&mut pass);
                    }
                }
                if let (Some(c), false) = (&extras.capture, last) {
                    let (_, bi) = c.after[part];
                    let bytes = c.src.byte_size();
                    let dst = c.buffer.offset + ((bi * steps + j) as u64) * bytes;
                    enc.copy_buffer_to_buffer(
                        &c.src.buffer,
                        c.src.offset,
                        &c.buffer.buffer,
                        dst,
                        bytes,
                    );
                }
                start = end;
            }
        }
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("tail"),
                timestamp_writes: tw(steps + 1, true, true),
            });
            for d in &self.tail {
                d.record(&mut pass);
            }
        }
        // Call-constant sources: copy the cached K/V of the captured blocks.
        if let Some(c) = &extras.capture {
            for (bi, t) in c.caches.iter().enumerate() {
                let bytes = t.byte_size();
                enc.copy_buffer_to_buffer(
                    &t.buffer,
                    t.offset,
                    &c.buffer.buffer,
                    c.buffer.offset + bi as u64 * bytes,
                    bytes,
                );
            }
        }
        let Some((prof, _)) = timing else {
            return ctx.submit_wait("policy call", enc);
        };
        let qs = qs.expect("query set exists when timing");
        let bytes = count as u64 * 8;
        let resolve = ctx.empty(
            "timestamps",
            &[count as usize * 2],
            ewam_kernels::Dtype::U32,
        )?;
        let resolve_buf = ewam_kernels::gpu::scoped(device, "timestamp buffer", || {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("timestamp resolve"),
                size: bytes.div_ceil(256) * 256,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            })
        })?;
        enc.resolve_query_set(&qs, 0..count, &resolve_buf, 0);
        enc.copy_buffer_to_buffer(&resolve_buf, 0, &resolve.buffer, 0, bytes);
        ctx.submit_wait("policy call", enc)?;
        let raw = ctx.download_u32(&resolve)?;
        let ts: Vec<u64> = raw
            .chunks_exact(2)
            .map(|c| c[0] as u64 | (c[1] as u64) << 32)
            .collect();
        let period = ctx.queue().get_timestamp_period() as f64 * 1e-6; // ms per tick
        let span = |a: usize, b: usize| ts[b].saturating_sub(ts[a]) as f64 * period;
        prof.source = Some(TimingSource::Timestamps);
        prof.once_ms = span(0, 1);
        prof.step_ms = (0..steps).map(|j| span(2 + 2 * j, 3 + 2 * j)).collect();
        prof.tail_ms = span(2 * (steps + 1), 2 * (steps + 1) + 1);
        if inside {
            let mut k = 2 * passes;
            for (list, is_step) in [
                (self.once.iter().collect::<Vec<_>>(), false),
                (step_list.clone(), true),
            ] {
                for d in list {
                    prof.dispatches
                        .push((d.label.clone(), d.family, span(k, k + 1), is_step));
                    k += 1;
                }
                k += 1; // the closing timestamp of that pass
            }
        }
        Ok(())
    }

    /// Capture buffers and injected dispatches of one call.
    fn extras(&self, ctx: &Context, call: &CallOptions) -> Result<Extras> {
        let mut ex = Extras::default();
        let g = self.geom();
        let hd = g.hd;
        let cs = &self.capture_src;
        // Where a stream's K/V live: (per step, tensor of one block or the
        // per-layer caches, rows, ld, k offset).
        let layout = |src: KvSource| -> (bool, Option<&Tensor>, &[Tensor], usize, usize, usize) {
            match src {
                KvSource::Future => (true, Some(&cs.qkv_video), &[], g.b * g.tv, 3 * hd, hd),
                KvSource::Condition if g.full => {
                    (true, Some(&cs.qkv_video), &[], g.b * g.tv, 3 * hd, hd)
                }
                KvSource::Condition => (false, None, &cs.cond_cache, g.b * g.tc, 2 * hd, 0),
                KvSource::Action => (true, Some(&cs.qkv_action), &[], g.b * g.ta, 3 * hd, hd),
                KvSource::Vl => (false, None, &cs.vl_cache, g.b * g.n, 2 * hd, 0),
            }
        };
        if let Some(cap) = call.capture {
            let (per_step, live, caches, rows, ld, k_offset) = layout(cap.source);
            let blocks = cap.blocks();
            let slices = if per_step { call.steps } else { 1 };
            let buffer = ctx.zeros(
                "kv capture",
                &[blocks, slices, rows, ld],
                ewam_kernels::Dtype::F32,
            )?;
            let mut run = CaptureRun {
                capture: cap,
                per_step,
                buffer,
                src: live.cloned().unwrap_or_else(|| caches[0].clone()),
                after: Vec::new(),
                caches: Vec::new(),
                rows,
                ld,
                k_offset,
            };
            if per_step {
                for j in &self.joint {
                    if (cap.first_block..=cap.last_block).contains(&j.layer) {
                        run.after.push((j.index, j.layer - cap.first_block));
                    }
                }
            } else {
                run.caches = caches[cap.first_block..=cap.last_block].to_vec();
            }
            ex.capture = Some(run);
        }
        if let Some(kv) = &call.inject {
            let (per_step, _, _, rows, ld, k_offset) = layout(kv.capture.source);
            if kv.per_step != per_step || kv.rows != rows || kv.ld != ld || kv.k_offset != k_offset
            {
                return Err(Error::arg(
                    "call",
                    "--inject",
                    format!(
                        "captured {} K/V of {} rows x {} (per step: {}) do not fit this model and batch ({} rows x {}, per step: {per_step}): another config or token count",
                        kv.capture.source.name(), kv.rows, kv.ld, kv.per_step, rows, ld
                    ),
                ));
            }
            let blocks = kv.capture.blocks();
            let slices = if per_step { kv.steps } else { 1 };
            if kv.data.len() != blocks * slices * rows * ld {
                return Err(Error::arg(
                    "call",
                    "--inject",
                    format!(
                        "{} values for [{blocks}, {slices}, {rows}, {ld}]",
                        kv.data.len()
                    ),
                ));
            }
            let buf = ctx.upload_f32("kv inject", &[kv.data.len()], &kv.data)?;
            let mask = kv
                .capture
                .source
                .sources()
                .iter()
                .fold(0u32, |m, s| m | s.bit());
            let per_block = slices * rows * ld;
            for j in &self.joint {
                if !(kv.capture.first_block..=kv.capture.last_block).contains(&j.layer) {
                    continue;
                }
                let bi = j.layer - kv.capture.first_block;
                let slice = buf.slice(bi * per_block, &[per_block], "kv inject[block]")?;
                let tel = TelemetryOut {
                    buffer: &self.bufs.telemetry,
                    base: j.tel_base,
                    step_stride: cs.tel_per_step,
                };
                let args = AttentionArgs {
                    label: &format!("blocks.{}.joint_attn(injected)", j.layer),
                    heads: self.cfg.heads,
                    head_dim: self.cfg.head_dim,
                    slots: [
                        j.slots[0].as_ref(),
                        j.slots[1].as_ref(),
                        j.slots[2].as_ref(),
                        j.slots[3].as_ref(),
                        Some(&slice),
                    ],
                    out: &cs.attn_out,
                    qtiles: &self.tiles_joint.qt,
                    ktiles: &self.tiles_joint.kt,
                    n_qtiles: self.tiles_joint.q_cap,
                    telemetry: Some(tel),
                    step: Some(&self.bufs.cur_step),
                    hide_mask: hidden_mask(&call.interventions, j.layer),
                    inject: Some(Inject {
                        sources: mask,
                        base: k_offset,
                        step_stride: if per_step { rows * ld } else { 0 },
                        ld,
                    }),
                    kv_f16: false,
                    strategy: Default::default(),
                };
                ex.overrides.insert(j.index, attention_gpu(ctx, &args)?);
            }
            ex.inject_buffer = Some(buf);
        }
        Ok(ex)
    }

    /// Read back the captured K/V.
    fn read_capture(
        &self,
        ctx: &Context,
        call: &CallOptions,
        ex: &Extras,
    ) -> Result<Option<KvData>> {
        let Some(c) = &ex.capture else {
            return Ok(None);
        };
        Ok(Some(KvData {
            capture: c.capture,
            per_step: c.per_step,
            steps: if c.per_step { call.steps } else { 1 },
            rows: c.rows,
            ld: c.ld,
            k_offset: c.k_offset,
            data: ctx.download(&c.buffer)?,
        }))
    }

    /// Profile by separate submissions timed on the host.
    fn host_profile(
        &self,
        ctx: &Context,
        steps: usize,
        flow: &ewam_kernels::Dispatch,
    ) -> Result<CallProfile> {
        let mut p = CallProfile {
            source: Some(TimingSource::HostSubmits),
            ..Default::default()
        };
        let t = Instant::now();
        ctx.run("once", &self.once)?;
        p.once_ms = t.elapsed().as_secs_f64() * 1e3;
        for j in 0..steps {
            let t = Instant::now();
            let mut enc = ctx.encoder("step");
            for c in &self.step_copies {
                enc.copy_buffer_to_buffer(
                    &c.src.buffer,
                    c.src.offset + c.src_base + j as u64 * c.src_step,
                    &c.dst.buffer,
                    c.dst.offset + c.dst_off,
                    c.bytes,
                );
            }
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("step"),
                    timestamp_writes: None,
                });
                for d in self.step.iter().chain(std::iter::once(flow)) {
                    d.record(&mut pass);
                }
            }
            ctx.submit_wait("step", enc)?;
            p.step_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let t = Instant::now();
        ctx.run("tail", &self.tail)?;
        p.tail_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(p)
    }

    pub(crate) fn upload(&self, ctx: &Context, inp: &Inputs, call: &CallOptions) -> Result<()> {
        let cfg = &self.cfg;
        let g = self.geom();
        let b = &self.bufs;
        let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
        // vl.hidden [B, S, N, D] -> [S, B, N, D].
        let (s_l, n, dvl) = (cfg.vl.source_layers, g.n, cfg.vl.dim);
        let per = n * dvl;
        let mut vl = vec![0.0f32; inp.vl_hidden.len()];
        for bi in 0..g.b {
            for l in 0..s_l {
                vl[(l * g.b + bi) * per..][..per]
                    .copy_from_slice(&inp.vl_hidden[(bi * s_l + l) * per..][..per]);
            }
        }
        ctx.write_bytes(&b.vl_hidden, &f32s(&vl))?;
        ctx.write_bytes(&b.cond_latent, &f32s(&inp.cond_latent))?;
        ctx.write_bytes(&b.state, &f32s(&inp.state))?;
        if let Some(t) = &b.text {
            ctx.write_bytes(t, &f32s(&inp.text_context))?;
        }
        ctx.write_bytes(&b.x_video, &f32s(&inp.video_noise))?;

        // Action chunk, RTC inputs and per-row slots.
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
        ctx.write_bytes(&b.x_action, &f32s(&x_a))?;
        ctx.write_bytes(&b.rtc_prefix, &f32s(&prefix))?;
        ctx.write_bytes(&b.rtc_delay, bytemuck::cast_slice(&delay))?;
        ctx.write_bytes(&b.rtc_weights, &f32s(&weights))?;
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
        ctx.write_bytes(&b.slots_video, bytemuck::cast_slice(&sv))?;
        ctx.write_bytes(&b.slots_action, bytemuck::cast_slice(&sa))?;
        ctx.write_bytes(&b.slots_chunk, bytemuck::cast_slice(&sc))?;

        // Timestep slots [0, t_0, .., t_{N-1}] (padded), sigmas and step indices.
        let sig_v = sigmas(call.steps, cfg.video.shift);
        let sig_a = sigmas(call.steps, cfg.action.shift);
        for (tb, sig) in [(&self.time_v, &sig_v), (&self.time_a, &sig_a)] {
            let mut t = vec![0.0f64; g.slots];
            for j in 0..call.steps {
                t[1 + j] = timestep(sig[j]);
            }
            ctx.write_bytes(&tb.times, &f32s(&time_pieces(&t)))?;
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
        ctx.write_bytes(&b.sigmas_all, &f32s(&table))?;
        let idx: Vec<u32> = (0..self.shape.max_steps as u32).collect();
        ctx.write_bytes(&b.steps_all, bytemuck::cast_slice(&idx))?;

        // Tile lists.
        let masks: Vec<Vec<bool>> = (0..g.b)
            .map(|bi| inp.image_mask_of(bi).iter().map(|&m| m == 1).collect())
            .collect();
        let streams = joint_streams(self, &inp.vl_lengths, &masks);
        let slot_len = self.slot_lengths();
        let (queries, vis) = joint_queries(self);
        let segs = joint_segments(&streams, queries, &vis, g.b, true)?;
        let tl = TileList::build(&segs, g.hd, &slot_len.joint)?;
        if tl.tel_segment.len() != self.tel_tiles {
            return Err(Error::Internal(format!(
                "{} telemetry tiles, plan has {}",
                tl.tel_segment.len(),
                self.tel_tiles
            )));
        }
        write_tiles(ctx, &self.tiles_joint, &tl, "joint")?;
        let segs = joint_segments(&streams, &["vl"], &vis, g.b, false)?;
        write_tiles(
            ctx,
            &self.tiles_vl,
            &TileList::build(&segs, g.hd, &slot_len.vl)?,
            "vl",
        )?;
        if let Some(tb) = &self.tiles_cond {
            let segs = joint_segments(
                &streams,
                &["condition"],
                &Visibility::spec(false),
                g.b,
                false,
            )?;
            write_tiles(
                ctx,
                tb,
                &TileList::build(&segs, g.hd, &slot_len.cond)?,
                "condition",
            )?;
        }
        for (tb, rows) in [(&self.tiles_cross, g.tv), (&self.tiles_cross_cond, g.tc)] {
            if let Some(tb) = tb {
                let streams = self.cross_streams(rows);
                let vis = Visibility::default().with("video", &["text"]);
                let segs = joint_segments(&streams, &["video"], &vis, g.b, false)?;
                write_tiles(
                    ctx,
                    tb,
                    &TileList::build(&segs, g.hd, &slot_len.cross(rows))?,
                    "cross",
                )?;
            }
        }
        // Interventions: hide masks per block.
        for j in &self.joint {
            let hidden = hidden_sources(&call.interventions, j.layer);
            let mask = hidden
                .iter()
                .enumerate()
                .filter(|(_, &h)| h)
                .fold(0u32, |m, (i, _)| m | 1 << i);
            self.step[j.index].rewrite_params(ctx.queue(), &j.params.with_hide_mask(mask));
        }
        Ok(())
    }

    fn read_outputs(&self, ctx: &Context, call: &CallOptions) -> Result<Outputs> {
        let g = self.geom();
        let b = &self.bufs;
        let action = ctx.download(&b.x_action)?;
        let future_latent = ctx.download(&b.x_video)?;
        let phase = ctx.download(&b.phase)?;
        let allocation = if call.telemetry {
            let tel = ctx.download(&b.telemetry)?;
            let (layers, heads) = (self.cfg.layers, self.cfg.heads);
            let per_step = layers * self.tel_tiles * heads * 5;
            // Telemetry tiles are in segment order: sample-major, and within a
            // sample only the action segment carries telemetry, in row order.
            let tiles_per_sample = self.tel_tiles / g.b;
            let mut out = vec![0.0f32; g.b * call.steps * layers * 5];
            for bi in 0..g.b {
                for j in 0..call.steps {
                    for l in 0..layers {
                        let mut sum = [0.0f64; 5];
                        for t in 0..tiles_per_sample {
                            let tile = bi * tiles_per_sample + t;
                            for h in 0..heads {
                                let o =
                                    j * per_step + ((l * self.tel_tiles + tile) * heads + h) * 5;
                                for (s, v) in sum.iter_mut().enumerate() {
                                    *v += tel[o + s] as f64;
                                }
                            }
                        }
                        let total: f64 = sum.iter().sum();
                        let o = ((bi * call.steps + j) * layers + l) * 5;
                        for s in 0..5 {
                            out[o + s] = if total > 0.0 {
                                (sum[s] / total) as f32
                            } else {
                                0.0
                            };
                        }
                    }
                }
            }
            Some(out)
        } else {
            None
        };

        Ok(Outputs {
            batch: g.b,
            steps: call.steps,
            action,
            future_latent,
            phase,
            allocation,
            captured: None,
        })
    }
}
