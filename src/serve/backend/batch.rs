//! The GPU worker: one thread owns the [`Engine`] and runs every call, so
//! calls on the device are serialised. It gathers requests into batches:
//!
//! - it blocks for the first request, then keeps taking requests until
//!   `max_batch` are gathered or the batch window has passed since the first
//!   one *arrived* (a request that waited behind a running batch does not
//!   wait again); with a window of 0 it takes exactly what is already queued;
//! - requests whose client has gone away are dropped before the call;
//! - the gathered requests are split by [`GroupKey`] (VL rows and source,
//!   text rows, RTC use), arrival order kept, and each group runs as one call
//!   on the plan for its batch size; sample i of the call gets reply i;
//! - pixel observations (a server with `--vl`) batch with those whose prompt
//!   has the same N tokens (the policy's VL inputs are stacked, N rows per
//!   sample); their Qwen3-VL dispatches run first in the call's command
//!   buffer (see [`super::front`]), after the bundle's VAE encoder's when
//!   the server has one (`--bundle`; observations with a precomputed
//!   `video/cond_latent` batch apart from those the VAE encodes). The first call of a new N (or batch size
//!   at that N) builds its policy plan, as the first of a new shape of VL
//!   plan does; the engine keeps every policy plan it builds, so a server
//!   seeing many prompt lengths holds one per (N, batch size) seen
//!   (`--vl-tokens` bounds N). Grouping by N, rather than padding every
//!   pixel sample to `--vl-tokens`, keeps each reply exactly what
//!   `ewam infer --vl` computes for the same pixels;
//! - a sample whose outputs hold NaN or Inf (the call's on-device check,
//!   per sample) gets an error naming them instead of actions; the other
//!   samples of its batch get theirs.
//!
//! Each sample's noise was resolved from its own seed at parse time and every
//! per-sample quantity (VL length, image mask, RTC delay) travels with it, so
//! a sample's reply does not depend on the other samples of its batch
//! (`tests/serve.rs` checks this bit for bit).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use super::observation::GroupKey;
use crate::models::ewam::call::CallOptions;
use crate::models::ewam::flow::Rtc;
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{Engine, PlanOptions};
use crate::pipeline::front::CallResult;
use crate::pipeline::{FrontEnd, FrontRequest};

/// Server timings of one reply (`server_timing` in the reply).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// The whole batch on the worker: stacking, upload, GPU, readback.
    pub infer_ms: f64,
    /// Submit to completion of the call's command buffer (host clock).
    pub gpu_ms: f64,
    /// From the request's arrival at the worker's queue to its batch's start.
    pub queue_ms: f64,
    /// Samples in the call that produced this reply.
    pub batch_size: usize,
}

/// The result of one request.
#[derive(Debug, Clone)]
pub struct Reply {
    /// `[chunk, action_dim]`
    pub action: Vec<f32>,
    pub phase: f32,
    pub timing: Timing,
    /// When the observation asked for it (`attention_allocation`).
    pub allocation: Option<Allocation>,
    /// The subtask decoder's generated ids, up to the end (post-trained
    /// models, SPEC section 12).
    pub subtask_tokens: Option<Vec<i32>>,
}

/// One sample's attention allocation (SPEC section 8).
#[derive(Debug, Clone, PartialEq)]
pub struct Allocation {
    pub steps: usize,
    /// The action queries' `[steps, layers, 5]`.
    pub actions: Vec<f32>,
    /// Every query stream's `[steps, layers, 4, 5]`.
    pub queries: Vec<f32>,
}

/// One queued request.
pub struct Job {
    pub inputs: Inputs,
    pub key: GroupKey,
    /// The front end's work of a pixel observation.
    pub front: Option<FrontRequest>,
    /// The observation asked for the attention allocation.
    pub telemetry: bool,
    pub arrived: Instant,
    pub reply: oneshot::Sender<Result<Reply, String>>,
}

/// How the worker batches and calls.
#[derive(Debug, Clone)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub window: Duration,
    pub steps: usize,
    pub rtc: Option<Rtc>,
}

/// Counters, shared with the server for its summary.
#[derive(Debug, Default)]
pub struct Stats {
    pub requests: AtomicU64,
    pub calls: AtomicU64,
    pub cancelled: AtomicU64,
    pub failed_calls: AtomicU64,
    /// Requests answered with an error because their outputs were non-finite.
    pub non_finite: AtomicU64,
    /// Pixel observations whose VL hidden states were computed.
    pub vl_computed: AtomicU64,
    /// Pixel observations whose VL hidden states came from the cache (or
    /// from an identical observation of the same batch).
    pub vl_cached: AtomicU64,
    /// Condition latents the bundle's VAE encoded (`--bundle`).
    pub vae_encoded: AtomicU64,
}

/// Run until every sender of `rx` is gone; `front`: the VL front end of a
/// server started with `--vl`.
pub fn worker(
    engine: Engine,
    front: Option<FrontEnd>,
    cfg: BatchConfig,
    rx: Receiver<Job>,
    stats: Arc<Stats>,
) {
    while let Ok(first) = rx.recv() {
        let deadline = first.arrived + cfg.window;
        let mut pending = vec![first];
        while pending.len() < cfg.max_batch {
            match rx.try_recv() {
                Ok(j) => {
                    pending.push(j);
                    continue;
                }
                Err(TryRecvError::Disconnected) => break,
                Err(TryRecvError::Empty) => {}
            }
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            match rx.recv_timeout(deadline - now) {
                Ok(j) => pending.push(j),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => break,
            }
        }
        let before = pending.len();
        pending.retain(|j| !j.reply.is_closed());
        stats
            .cancelled
            .fetch_add((before - pending.len()) as u64, Ordering::Relaxed);
        // Groups in order of first appearance.
        let mut groups: Vec<(GroupKey, Vec<Job>)> = Vec::new();
        for j in pending {
            match groups.iter_mut().find(|(k, _)| *k == j.key) {
                Some((_, g)) => g.push(j),
                None => groups.push((j.key, vec![j])),
            }
        }
        for (key, jobs) in groups {
            run_group(&engine, front.as_ref(), &cfg, key, jobs, &stats);
        }
    }
}

fn run_group(
    engine: &Engine,
    front: Option<&FrontEnd>,
    cfg: &BatchConfig,
    key: GroupKey,
    jobs: Vec<Job>,
    stats: &Stats,
) {
    let start = Instant::now();
    // Telemetry is computed in every call; reading it back is per call, and
    // only the samples that asked get it.
    let call = CallOptions {
        steps: cfg.steps,
        telemetry: jobs.iter().any(|j| j.telemetry),
        rtc: if key.rtc { cfg.rtc } else { None },
        ..Default::default()
    };
    let batch = Inputs::stack(&jobs.iter().map(|j| &j.inputs).collect::<Vec<_>>());
    let result = batch.and_then(|batch| match (key.front, front) {
        (false, _) => engine.run_each(&batch, &call, PlanOptions::default()),
        (true, front) => run_front(engine, front, &batch, &call, &jobs, stats),
    });
    answer(engine, jobs, result, start, stats);
}

/// A group of pixel observations: Qwen3-VL and the policy in one call.
fn run_front(
    engine: &Engine,
    front: Option<&FrontEnd>,
    batch: &Inputs,
    call: &CallOptions,
    jobs: &[Job],
    stats: &Stats,
) -> crate::Result<CallResult> {
    let front = front.ok_or_else(|| {
        crate::Error::Internal("a pixel observation reached a worker without --vl".into())
    })?;
    let reqs = jobs
        .iter()
        .map(|j| j.front.as_ref())
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| crate::Error::Internal("a front-end group without pixels".into()))?;
    let (result, counts) = front.call(engine, batch, call, PlanOptions::default(), &reqs)?;
    stats
        .vl_computed
        .fetch_add(counts.computed as u64, Ordering::Relaxed);
    let shared = reqs.len() - counts.computed;
    stats.vl_cached.fetch_add(shared as u64, Ordering::Relaxed);
    stats
        .vae_encoded
        .fetch_add(counts.encoded as u64, Ordering::Relaxed);
    Ok(result)
}

/// Send each job its reply (or the call's error).
fn answer(
    engine: &Engine,
    jobs: Vec<Job>,
    result: crate::Result<CallResult>,
    start: Instant,
    stats: &Stats,
) {
    let infer_ms = start.elapsed().as_secs_f64() * 1e3;
    stats.calls.fetch_add(1, Ordering::Relaxed);
    stats
        .requests
        .fetch_add(jobs.len() as u64, Ordering::Relaxed);
    let n = jobs.len();
    match result {
        Ok((out, t, checks)) => {
            let per = engine.config().chunk_len();
            let per_step = engine.config().layers * 5;
            let slice = |v: &Option<Vec<f32>>, i: usize, n: usize| {
                v.as_ref().map(|v| v[i * n..(i + 1) * n].to_vec())
            };
            for (i, (j, check)) in jobs.into_iter().zip(checks).enumerate() {
                if let Err(e) = check {
                    stats.non_finite.fetch_add(1, Ordering::Relaxed);
                    eprintln!("ewam serve: sample {i} of a batch of {n}: {e}");
                    let _ = j.reply.send(Err(format!("inference failed: {e}")));
                    continue;
                }
                let reply = Reply {
                    action: out.action[i * per..(i + 1) * per].to_vec(),
                    phase: out.phase[i],
                    subtask_tokens: out.subtask.as_ref().map(|s| s.ids(i).to_vec()),
                    allocation: match (j.telemetry, &out.allocation) {
                        (true, Some(_)) => Some(Allocation {
                            steps: out.steps,
                            actions: slice(&out.allocation, i, out.steps * per_step)
                                .unwrap_or_default(),
                            queries: slice(&out.allocation_queries, i, out.steps * per_step * 4)
                                .unwrap_or_default(),
                        }),
                        _ => None,
                    },
                    timing: Timing {
                        infer_ms,
                        gpu_ms: t.gpu_ms,
                        queue_ms: start.saturating_duration_since(j.arrived).as_secs_f64() * 1e3,
                        batch_size: n,
                    },
                };
                // The client may have gone away meanwhile: nobody to tell.
                let _ = j.reply.send(Ok(reply));
            }
        }
        Err(e) => {
            stats.failed_calls.fetch_add(1, Ordering::Relaxed);
            eprintln!("ewam serve: a call of batch {n} failed: {e}");
            for j in jobs {
                let _ = j.reply.send(Err(format!("inference failed: {e}")));
            }
        }
    }
}
