//! Measuring a call: GPU timestamps around passes (and dispatches) when the
//! adapter has them, else host timing of separate submissions.

use std::time::Instant;

use ewam_kernels::{Dispatch, Error, Gpu, Result};

use super::super::plan::Plan;
use super::Front;
use crate::context::Context;
use crate::models::ewam::call::{CallOptions, Outputs};
use crate::models::ewam::io::Inputs;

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
    /// Host time encoding the call's command buffers (ms; 0 when host-timed
    /// by separate submits).
    pub encode_ms: f64,
}

impl CallProfile {
    pub fn total_ms(&self) -> f64 {
        self.once_ms + self.step_ms.iter().sum::<f64>() + self.tail_ms
    }
}

impl Plan {
    /// Run one call and measure its parts (see [`Profile`]).
    pub fn run_profiled(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
        profile: Profile,
    ) -> Result<(Outputs, CallProfile)> {
        self.run_profiled_front(ctx, inputs, call, profile, None)
    }

    /// [`Plan::run_profiled`] with a front end recorded first (its
    /// dispatches and its copies into `vl.hidden` / `video.cond_latent`),
    /// outside the timed parts. A bundle's profile passes a front with no
    /// dispatches: it ran them in its own timed submissions, and only the
    /// copies remain.
    pub fn run_profiled_front(
        &mut self,
        ctx: &Context,
        inputs: &Inputs,
        call: &CallOptions,
        profile: Profile,
        front: Option<&Front<'_>>,
    ) -> Result<(Outputs, CallProfile)> {
        self.check_inputs(inputs, call)?;
        if let Some(f) = front {
            self.check_front(f)?;
        }
        let tiles = self.upload(ctx, inputs, call, front.is_none())?;
        let flow = self.flow_dispatch(ctx, call.rtc.as_ref())?;
        let extras = self.extras(ctx, call)?;
        let features = ctx.features();
        let prof = if profile == Profile::Off {
            let encode_ms = self.record_submit(ctx, call.steps, &flow, &extras, front, None)?;
            CallProfile {
                encode_ms,
                ..CallProfile::default()
            }
        } else if features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            let inside = profile == Profile::Dispatches
                && features.contains(wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES);
            let mut p = CallProfile::default();
            p.encode_ms = self.record_submit(
                ctx,
                call.steps,
                &flow,
                &extras,
                front,
                Some((&mut p, inside)),
            )?;
            p
        } else {
            if call.capture.is_some() || call.inject.is_some() {
                return Err(Error::arg(
                    "profile",
                    "--capture/--inject",
                    "host-timed profiling runs plain calls only",
                ));
            }
            self.host_profile(ctx, call.steps, &flow, front)?
        };
        let mut out = self.read_outputs(ctx, &tiles, call)?;
        out.captured = self.read_capture(ctx, call, &extras)?;
        Ok((out, prof))
    }

    /// Profile by separate submissions timed on the host (a front end's
    /// submission first, untimed).
    fn host_profile(
        &self,
        ctx: &Context,
        steps: usize,
        flow: &Dispatch,
        front: Option<&Front<'_>>,
    ) -> Result<CallProfile> {
        let mut p = CallProfile {
            source: Some(TimingSource::HostSubmits),
            ..Default::default()
        };
        if let Some(f) = front {
            let mut enc = ctx.encoder("front end");
            self.record_front(&mut enc, f)?;
            ctx.submit_wait("front end", enc)?;
        }
        let t = Instant::now();
        ctx.run("once", &self.once)?;
        p.once_ms = t.elapsed().as_secs_f64() * 1e3;
        for j in 0..steps {
            let t = Instant::now();
            let mut enc = ctx.encoder("step");
            self.copy_step_rows(&mut enc, j);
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
}
