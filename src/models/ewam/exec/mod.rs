//! One policy call on a [`Plan`], split by job:
//! - `upload`: the call's inputs and tables (VL hidden states transposed to
//!   layer-major, latents, state, text, RTC prefix/delay/soft mask, the
//!   timestep pieces of every timestep row, per-step sigmas and indices,
//!   per-row timestep rows, attention tile lists, intervention hide masks);
//! - `record`: once / steps / tail into one command buffer, one submission,
//!   optionally with timestamps;
//! - `profile`: the split of a call's time (timestamps or host submits);
//! - `capture`: K/V capture copies and injected attention launches;
//! - `checks`: the non-finite checks' flag slots, reset and read per sample.
//!
//! A call rewrites the plan's buffers and parameter blocks, so it takes the
//! plan `&mut`: two calls can never share one plan at once.

mod capture;
mod checks;
mod front;
mod profile;
mod record;
mod upload;

use std::time::Instant;

use ewam_kernels::attention::TileList;
use ewam_kernels::{Error, Result};

pub use checks::merge as merge_checks;
pub use front::Front;
pub use profile::{CallProfile, Profile, TimingSource};

use super::layout::CallTiles;
use super::plan::Plan;
use super::visibility::{rows_of, Query};
use crate::context::Context;
use crate::models::ewam::call::{hidden_sources, CallOptions, Outputs, Subtask};
use crate::models::ewam::io::Inputs;

/// Host-side timings of one call.
#[derive(Debug, Clone, Copy, Default)]
pub struct CallTiming {
    /// Writing inputs and tables.
    pub upload_ms: f64,
    /// Submit to completion (GPU work of all steps).
    pub gpu_ms: f64,
    /// Of `gpu_ms`, the host's time encoding the call's command buffers
    /// (overlapped with the GPU after the first).
    pub encode_ms: f64,
    /// Reading the outputs back.
    pub readback_ms: f64,
}

/// The hide mask of block `layer` under `interventions`.
pub(crate) fn hidden_mask(
    interventions: &[crate::models::ewam::call::Intervention],
    layer: usize,
) -> u32 {
    hidden_sources(interventions, layer)
        .iter()
        .enumerate()
        .filter(|(_, &h)| h)
        .fold(0u32, |m, (i, _)| m | 1 << i)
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

    /// Run one call: inputs must be resolved (noise present). Non-finite
    /// outputs are an [`Error::NonFinite`] naming them and the samples.
    pub fn run(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
    ) -> Result<(Outputs, CallTiming)> {
        let (out, timing, checks) = self.run_each(ctx, inputs, call)?;
        checks::merge(checks)?;
        Ok((out, timing))
    }

    /// Run one call and return, beside the outputs, each sample's check:
    /// `Ok`, or an [`Error::NonFinite`] naming its non-finite outputs (a
    /// server answers the other samples).
    pub fn run_each(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
    ) -> Result<(Outputs, CallTiming, Vec<Result<()>>)> {
        self.run_each_front(ctx, inputs, call, None)
    }

    /// [`Plan::run`] with a front end recorded first in the same command
    /// buffer: its hidden states are the call's `vl.hidden` (the inputs'
    /// own `vl_hidden` is then not read and may be empty).
    pub fn run_with_front(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
        front: &Front<'_>,
    ) -> Result<(Outputs, CallTiming)> {
        let (out, timing, checks) = self.run_each_front(ctx, inputs, call, Some(front))?;
        checks::merge(checks)?;
        Ok((out, timing))
    }

    /// [`Plan::run_each`], optionally with a front end.
    pub fn run_each_front(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
        front: Option<&Front<'_>>,
    ) -> Result<(Outputs, CallTiming, Vec<Result<()>>)> {
        self.check_inputs(inputs, call)?;
        if let Some(f) = front {
            self.check_front(f)?;
        }
        let t0 = Instant::now();
        let tiles = self.upload(ctx, inputs, call, front.is_none())?;
        let flow = self.flow_dispatch(ctx, call.rtc.as_ref())?;
        let extras = self.extras(ctx, call)?;
        let t1 = Instant::now();
        let encode_ms = self.record_submit(ctx, call.steps, &flow, &extras, front, None)?;
        let t2 = Instant::now();
        let mut out = self.read_outputs(ctx, &tiles, call)?;
        out.captured = self.read_capture(ctx, call, &extras)?;
        let checks = self.sample_checks(ctx)?;
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok((
            out,
            CallTiming {
                upload_ms: ms(t0, t1),
                gpu_ms: ms(t1, t2),
                encode_ms,
                readback_ms: ms(t2, t3),
            },
            checks,
        ))
    }

    /// The attention allocation `[B, steps, layers, 4, 5]` of every query
    /// stream (SPEC section 8) from the raw telemetry of the joint attention
    /// (`joint`: per step, layer, tile, head, source) and of the
    /// once-per-call passes (`once`: per layer, tile, head, source; the same
    /// at every step), with each call's tile lists `tiles` naming the
    /// sample and stream of every telemetry tile.
    fn allocation_queries(
        &self,
        joint: &[f32],
        once: &[(Query, &TileList, Vec<f32>)],
        tiles: &CallTiles,
        steps: usize,
    ) -> Vec<f32> {
        let g = self.geom();
        let (layers, heads) = (self.cfg.layers, self.cfg.heads);
        const ROWS: usize = Query::TELEMETRY.len();
        let streams = self.layout.step_queries();
        // Per (sample, step, layer, stream): summed over tiles in row order, then heads.
        let mut sums = vec![[0.0f64; 5]; g.b * steps * layers * ROWS];
        let mut add = |tel: &[f32], j: usize, l: usize, tile: usize, b: usize, q: Query| {
            let sum = &mut sums[((b * steps + j) * layers + l) * ROWS + q.telemetry_row()];
            for h in 0..heads {
                let o = (tile * heads + h) * 5;
                for (s, v) in sum.iter_mut().enumerate() {
                    *v += tel[o + s] as f64;
                }
            }
        };
        let per_layer = self.telemetry_tiles() * heads * 5;
        for j in 0..steps {
            for l in 0..layers {
                let tel = &joint[(j * layers + l) * per_layer..];
                for (tile, &seg) in tiles.joint.tel_segment.iter().enumerate() {
                    let (b, q) = (seg / streams.len(), streams[seg % streams.len()]);
                    add(tel, j, l, tile, b, q);
                }
                for (q, list, raw) in once {
                    let per_layer = raw.len() / layers;
                    let tel = &raw[l * per_layer..];
                    for (tile, &b) in list.tel_segment.iter().enumerate() {
                        add(tel, j, l, tile, b, *q);
                    }
                }
            }
        }
        sums.iter()
            .flat_map(|sum| {
                let total: f64 = sum.iter().sum();
                sum.map(|v| if total > 0.0 { (v / total) as f32 } else { 0.0 })
            })
            .collect()
    }

    /// Both allocations of a call, downloaded and reduced.
    fn read_allocation(
        &self,
        ctx: &Context,
        tiles: &CallTiles,
        steps: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let b = &self.bufs;
        let joint = ctx.download(&self.t(&b.telemetry)?)?;
        let mut once = Vec::new();
        for (q, list, buffer) in [
            (Query::Vl, &tiles.vl, &b.telemetry_vl),
            (Query::Condition, &tiles.cond, &b.telemetry_cond),
        ] {
            if let (Some(list), Some(buffer)) = (list, buffer) {
                once.push((q, list, ctx.download(&self.t(buffer)?)?));
            }
        }
        let queries = self.allocation_queries(&joint, &once, tiles, steps);
        Ok((rows_of(&queries, Query::Action), queries))
    }

    fn read_outputs(
        &self,
        ctx: &Context,
        tiles: &CallTiles,
        call: &CallOptions,
    ) -> Result<Outputs> {
        let b = &self.bufs;
        let (allocation, allocation_queries) = if call.telemetry {
            let (a, q) = self.read_allocation(ctx, tiles, call.steps)?;
            (Some(a), Some(q))
        } else {
            (None, None)
        };
        Ok(Outputs {
            batch: self.shape.batch,
            steps: call.steps,
            action: ctx.download(&self.t(&b.x_action)?)?,
            future_latent: ctx.download(&self.t(&b.x_video)?)?,
            phase: ctx.download(&self.t(&b.phase)?)?,
            allocation,
            allocation_queries,
            captured: None,
            subtask: self.read_subtask(ctx)?,
        })
    }

    /// The decoder's tokens (`-1` after the end) and lengths.
    fn read_subtask(&self, ctx: &Context) -> Result<Option<Subtask>> {
        let (Some(s), Some(c)) = (&self.bufs.subtask, &self.cfg.subtask) else {
            return Ok(None);
        };
        let state = ctx.download_u32(&self.t(&s.state)?)?;
        let n = self.shape.batch * c.max_tokens;
        let as_i32 = |v: &[u32]| v.iter().map(|&x| x as i32).collect::<Vec<_>>();
        Ok(Some(Subtask {
            tokens: as_i32(&state[..n]),
            length: as_i32(&state[n..n + self.shape.batch]),
        }))
    }
}
