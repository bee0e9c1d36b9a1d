//! K/V capture and injection: per-call additions to the recorded plan.
//!
//! A capture copies a stream's post-rope K/V in a block range: per-step
//! streams from their fused Q/K/V rows right after each captured block's
//! joint attention (the step's pass is split there), call-constant streams
//! from their caches once. An injection rebuilds the joint attention of the
//! blocks in range with the captured K/V bound as input 4 and the stream's
//! sources in the kernel's inject mask.

use std::collections::HashMap;

use ewam_kernels::attention::{attention_gpu, Inject};
use ewam_kernels::{Dispatch, Dtype, Error, Result, Tensor};

use super::super::layout::{input, Fused, KvLayout};
use super::super::plan::Plan;
use super::hidden_mask;
use crate::context::Context;
use crate::models::ewam::call::{CallOptions, KvCapture, KvData};

/// Per-call additions to the recorded plan.
#[derive(Default)]
pub(crate) struct Extras {
    /// Step-list indices whose dispatch is replaced (attention with input 4).
    pub overrides: HashMap<usize, Dispatch>,
    pub capture: Option<CaptureRun>,
    /// Keeps the injected K/V alive for the call.
    inject_buffer: Option<Tensor>,
}

pub(crate) struct CaptureRun {
    capture: KvCapture,
    layout: KvLayout,
    /// `[blocks, steps, rows, ld]`
    buffer: Tensor,
    /// The per-step source (one block's fused rows) copied after each captured block.
    src: Option<Tensor>,
    /// (step-list index after which to copy, block index within the capture).
    pub after: Vec<(usize, usize)>,
    /// Call-constant sources: the captured layers' caches.
    caches: Vec<Tensor>,
}

impl CaptureRun {
    /// Copy the per-step source after part `part` of step `j`.
    pub fn copy_block(&self, enc: &mut wgpu::CommandEncoder, part: usize, j: usize, steps: usize) {
        let (Some(src), Some(&(_, bi))) = (&self.src, self.after.get(part)) else {
            return;
        };
        let bytes = src.byte_size();
        let dst = self.buffer.offset + ((bi * steps + j) as u64) * bytes;
        enc.copy_buffer_to_buffer(&src.buffer, src.offset, &self.buffer.buffer, dst, bytes);
    }

    /// Copy the cached K/V of the captured blocks (call-constant sources).
    pub fn copy_caches(&self, enc: &mut wgpu::CommandEncoder) {
        for (bi, t) in self.caches.iter().enumerate() {
            let bytes = t.byte_size();
            let dst = self.buffer.offset + bi as u64 * bytes;
            enc.copy_buffer_to_buffer(&t.buffer, t.offset, &self.buffer.buffer, dst, bytes);
        }
    }
}

impl Plan {
    /// The fused Q/K/V rows of one block.
    fn fused(&self, f: Fused) -> Result<Tensor> {
        match f {
            Fused::Video => self.t(&self.temps.qkv_video),
            Fused::Action => self.t(&self.temps.qkv_action),
            Fused::Vl => match &self.temps.qkv_vl {
                Some(v) => self.t(v),
                None => Err(Error::Internal("no per-step VL rows in this plan".into())),
            },
        }
    }

    /// The per-layer caches of a call-constant stream.
    fn caches_of(&self, src: crate::models::ewam::call::KvSource) -> Result<Vec<Tensor>> {
        let v = match src {
            crate::models::ewam::call::KvSource::Vl => &self.bufs.vl_cache,
            _ => &self.bufs.cond_cache,
        };
        v.iter().map(|c| self.t(c)).collect()
    }

    fn capture_run(&self, ctx: &Context, cap: KvCapture, steps: usize) -> Result<CaptureRun> {
        let layout = self.layout.kv(cap.source);
        let slices = if layout.per_step { steps } else { 1 };
        let buffer = ctx.zeros(
            "kv capture",
            &[cap.blocks(), slices, layout.rows, layout.ld],
            Dtype::F32,
        )?;
        let range = cap.first_block..=cap.last_block;
        let mut run = CaptureRun {
            capture: cap,
            layout,
            buffer,
            src: None,
            after: Vec::new(),
            caches: Vec::new(),
        };
        match layout.fused {
            Some(f) => {
                run.src = Some(self.fused(f)?);
                for j in self.joint.iter().filter(|j| range.contains(&j.layer)) {
                    run.after.push((j.index, j.layer - cap.first_block));
                }
            }
            None => run.caches = self.caches_of(cap.source)?[range].to_vec(),
        }
        Ok(run)
    }

    /// Capture buffers and injected dispatches of one call.
    pub(super) fn extras(&self, ctx: &Context, call: &CallOptions) -> Result<Extras> {
        let mut ex = Extras::default();
        if let Some(cap) = call.capture {
            ex.capture = Some(self.capture_run(ctx, cap, call.steps)?);
        }
        let Some(kv) = &call.inject else {
            return Ok(ex);
        };
        let l = self.layout.kv(kv.capture.source);
        if kv.per_step != l.per_step
            || kv.rows != l.rows
            || kv.ld != l.ld
            || kv.k_offset != l.k_offset
        {
            return Err(Error::arg(
                "call",
                "--inject",
                format!(
                    "captured {} K/V of {} rows x {} (per step: {}) do not fit this model and batch ({} rows x {}, per step: {}): another config or token count",
                    kv.capture.source.name(), kv.rows, kv.ld, kv.per_step, l.rows, l.ld, l.per_step
                ),
            ));
        }
        let (blocks, slices) = (kv.capture.blocks(), if l.per_step { kv.steps } else { 1 });
        if kv.data.len() != blocks * slices * l.rows * l.ld {
            return Err(Error::arg(
                "call",
                "--inject",
                format!(
                    "{} values for [{blocks}, {slices}, {}, {}]",
                    kv.data.len(),
                    l.rows,
                    l.ld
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
        let per_block = slices * l.rows * l.ld;
        let range = kv.capture.first_block..=kv.capture.last_block;
        for j in self.joint.iter().filter(|j| range.contains(&j.layer)) {
            let bi = j.layer - kv.capture.first_block;
            let mut tensors = j.tensors.clone();
            tensors.inputs[input::INJECT] =
                Some(buf.slice(bi * per_block, &[per_block], "kv inject[block]")?);
            let label = format!("blocks.{}.joint_attn(injected)", j.layer);
            let mut args = j.spec.args(&tensors);
            args.label = &label;
            args.hide_mask = hidden_mask(&call.interventions, j.layer);
            args.inject = Some(Inject {
                sources: mask,
                base: l.k_offset,
                step_stride: if l.per_step { l.rows * l.ld } else { 0 },
                ld: l.ld,
            });
            // The launch and, with split-KV, its merge pass right after it.
            for (i, d) in attention_gpu(ctx, &args)?.into_iter().enumerate() {
                ex.overrides.insert(j.index + i, d);
            }
        }
        ex.inject_buffer = Some(buf);
        Ok(ex)
    }

    /// Read back the captured K/V.
    pub(super) fn read_capture(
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
            per_step: c.layout.per_step,
            steps: if c.layout.per_step { call.steps } else { 1 },
            rows: c.layout.rows,
            ld: c.layout.ld,
            k_offset: c.layout.k_offset,
            data: ctx.download(&c.buffer)?,
        }))
    }
}
