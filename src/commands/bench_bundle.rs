//! `ewam bench --bundle DIR`: the front end's parts of a bundle call,
//! apart from the policy's report (`ewam bench` on the bundle's policy
//! prints that one first).
//!
//! On the bundle's canvas and a synthetic camera image (the demo's), after
//! a warm-up (plans built, pipelines compiled), `reps` measured repetitions
//! of each part, min and median (host clock, submit to completion):
//! - the VAE encoder alone (one causal frame -> the condition latent);
//! - Qwen3-VL alone (the image and the demo's instruction -> hidden states);
//! - the whole call as ONE submission (VAE + Qwen3-VL + the policy's flow
//!   steps, the first `--steps` value), from host preparation to actions
//!   read back;
//! - one profiled call's split (VAE, Qwen3-VL, policy once per call, per
//!   step, phase head; GPU timestamps where the adapter has them);
//! - once, the VAE decoder on the call's predicted future latent (what
//!   `infer --future-png` adds).

use std::time::Instant;

use ewam_kernels::{Error, Result};

use crate::files::arrays::Arrays;
use crate::models::ewam::call::CallOptions;
use crate::pipeline::{BundleEngine, BundleOptions, BundleProfile, Observation};

/// One part's repeated measurement.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Part {
    pub min_ms: f64,
    pub median_ms: f64,
    /// FLOPs of one run (a multiply-add is 2); 0 where not counted.
    pub flops: f64,
    pub dispatches: usize,
}

/// The front end's figures.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BundleBench {
    pub adapter: String,
    pub bundle: String,
    pub canvas: [usize; 2],
    pub steps: usize,
    pub vae_encode: Part,
    pub qwen3vl: Part,
    pub one_submission: Part,
    pub profiled: ProfiledSplit,
    /// `(frames out, ms)` of decoding the predicted future latent once.
    pub future_decode: (usize, f64),
    pub host_peak_bytes: Option<u64>,
}

/// A profiled call's split (milliseconds).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ProfiledSplit {
    pub source: String,
    pub vae_ms: f64,
    pub vl_ms: f64,
    pub once_ms: f64,
    pub step_ms: Vec<f64>,
    pub tail_ms: f64,
}

impl From<&BundleProfile> for ProfiledSplit {
    fn from(p: &BundleProfile) -> Self {
        ProfiledSplit {
            source: p.front_source.map_or("-", |s| s.describe()).to_string(),
            vae_ms: p.vae_ms,
            vl_ms: p.vl_ms,
            once_ms: p.policy.once_ms,
            step_ms: p.policy.step_ms.clone(),
            tail_ms: p.policy.tail_ms,
        }
    }
}

/// `runs` timings (the first, a warm-up, dropped) as a [`Part`].
fn measure(reps: usize, mut run: impl FnMut() -> Result<()>) -> Result<Part> {
    let mut times = Vec::with_capacity(reps);
    for i in 0..=reps {
        let t = Instant::now();
        run()?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(Part {
        min_ms: times[0],
        median_ms: times[times.len() / 2],
        ..Default::default()
    })
}

/// Measure `be` (see the module documentation).
pub fn run(be: &BundleEngine, steps: usize, reps: usize) -> Result<BundleBench> {
    if reps == 0 {
        return Err(Error::arg("bench", "--reps", "must be >= 1"));
    }
    let ctx = be.ctx();
    let (h, w) = be.canvas();
    let image = crate::images::camera_image(h, w)?;
    let images = [image];

    // The parts on the pipeline's own front end: its recorded pass, each
    // model's launches timed apart (nothing cached).
    let req = be
        .front()
        .request(images.to_vec(), crate::images::CAMERA_INSTRUCTION)?;
    let ((vae_encode, qwen3vl), _) = be.front().run(ctx, &[&req], |pass| {
        let part = |label: &str, dispatches: &[&ewam_kernels::Dispatch]| -> Result<Part> {
            let mut p = measure(reps, || ctx.run(label, dispatches.iter().copied()))?;
            p.flops = dispatches.iter().map(|d| d.flops as f64).sum();
            p.dispatches = dispatches.len();
            Ok(p)
        };
        let vae = part("bench vae encode", &pass.vae)?;
        let vl = part("bench qwen3-vl", &pass.vl)?;
        Ok(((vae, vl), vec![false]))
    })?;

    let arrays = Arrays::new();
    let obs = Observation {
        images: &images,
        prompt: crate::images::CAMERA_INSTRUCTION,
        arrays: &arrays,
        label: "bench observation",
        seed: 0,
    };
    let call = CallOptions {
        steps,
        ..Default::default()
    };
    call.validate(be.config())?;
    let mut last = None;
    let one_submission = measure(reps, || {
        last = Some(be.pipeline.call(&obs, &call, BundleOptions::default())?.0);
        Ok(())
    })?;
    let (_, prof) = be.pipeline.profile(&obs, &call)?;
    let profiled = ProfiledSplit::from(&prof);

    let out = last.ok_or_else(|| Error::Internal("no measured bundle call".into()))?;
    be.decoder()?; // loaded before the clock starts
    let t0 = Instant::now();
    let frames = be.decode_future(&out)?;
    let future_decode = (frames.t(), t0.elapsed().as_secs_f64() * 1e3);

    Ok(BundleBench {
        adapter: ctx.describe(),
        bundle: be.bundle.dir.display().to_string(),
        canvas: [h, w],
        steps,
        vae_encode,
        qwen3vl,
        one_submission,
        profiled,
        future_decode,
        host_peak_bytes: super::common::host_peak_bytes(),
    })
}

/// The report as text.
pub fn render(b: &BundleBench) -> String {
    let mut s = String::new();
    s += &format!("bundle front end: {}\n", b.bundle);
    s += &format!("adapter: {}\n", b.adapter);
    s += &format!(
        "camera canvas {} x {}, {} flow steps\n",
        b.canvas[0], b.canvas[1], b.steps
    );
    let part = |name: &str, p: &Part| {
        let rate = if p.flops > 0.0 {
            format!(
                " ({} launches, {:.2} GFLOP, {:.1} GFLOP/s at the median)",
                p.dispatches,
                p.flops / 1e9,
                p.flops / 1e6 / p.median_ms.max(1e-9)
            )
        } else {
            String::new()
        };
        format!(
            "  {name:<34} min {:>9.1} ms, median {:>9.1} ms{rate}\n",
            p.min_ms, p.median_ms
        )
    };
    s += &part("VAE encode (one frame)", &b.vae_encode);
    s += &part("Qwen3-VL", &b.qwen3vl);
    s += &part("whole call, one submission", &b.one_submission);
    let p = &b.profiled;
    let per_step = p.step_ms.iter().sum::<f64>() / p.step_ms.len().max(1) as f64;
    s += &format!("one profiled call ({}):\n", p.source);
    s += &format!("  VAE encode {:.1} ms, Qwen3-VL {:.1} ms, policy once {:.1} ms, per step {:.1} ms x {}, phase head {:.1} ms\n",
        p.vae_ms, p.vl_ms, p.once_ms, per_step, p.step_ms.len(), p.tail_ms);
    s += &format!(
        "predicted future decode (VAE decoder, once): {} frames in {:.1} ms\n",
        b.future_decode.0, b.future_decode.1
    );
    if let Some(pk) = b.host_peak_bytes {
        s += &format!(
            "host peak resident memory: {:.0} MiB\n",
            pk as f64 / (1u64 << 20) as f64
        );
    }
    s
}
