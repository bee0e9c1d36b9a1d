//! The attention kernel tests' scenarios (tests/kernel_attention.rs for the
//! SIMT kernels, tests/kernel_attention_coop.rs for the matrix units): random
//! segment sizes, the stream layout of the engine's joint attention, and one
//! call compared with `attention_cpu`.

use ewam::kernels::attention::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::tolerance::Tolerance;
use ewam::kernels::{Dtype, Tensor};
pub use ewam::models::ewam::visibility::Source;
use ewam::models::ewam::visibility::{table, vl_row_sources, Mask};
use ewam::tensor::quantize;
use ewam::Context;

/// The kernels a test runs and how their results are held.
pub struct Kernels {
    pub strategies: Vec<AttentionStrategy>,
    /// Round the reference's inputs to f16 (the matrix units' operands).
    pub round_f16: bool,
    pub tol: Tolerance,
    /// Build the launches for adapters of this many subgroup lanes
    /// ([`super::gpu::Lanes`]; the driver keeps its own size).
    pub lanes: Option<u32>,
    /// Store the output as f16 (the matrix-unit kernel's GEMM-only output):
    /// compared with the reference rounded to f16, one f16 ulp (2^-10
    /// relative) on top of `tol`.
    pub out_f16: bool,
}

/// Sizes of one random scenario.
#[derive(Debug, Clone)]
pub struct Sizes {
    pub batch: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub cond: usize,
    pub future: usize,
    pub action: usize,
    pub vl_max: usize,
    pub vl: Vec<usize>,
}

/// Host copies of the inputs plus the stream layout.
pub struct Scenario {
    pub s: Sizes,
    pub inputs: Vec<Vec<f32>>,
    pub streams: Vec<Stream>,
    pub out_len: usize,
}

pub const VIDEO: usize = 0;
pub const ACTION: usize = 1;
pub const COND_CACHE: usize = 2;
pub const VL: usize = 3;

impl Scenario {
    /// Input 0: video q/k/v `[B, cond + future, 3 HD]`; input 1: action q/k/v;
    /// input 2: a condition K/V cache `[B, cond, 2 HD]` (used when
    /// `cond_cached`); input 3: VL q/k/v `[B, vl_max, 3 HD]`; input 4: injected
    /// K/V mirroring the video rows, `[steps = 2, B * (cond + future), 2 HD]`.
    /// Outputs share one buffer.
    pub fn new(rng: &mut SplitMix64, s: Sizes, cond_cached: bool) -> Scenario {
        let hd = s.heads * s.head_dim;
        let b = s.batch;
        let vrows = s.cond + s.future;
        let inputs = vec![
            super::rand(rng, b * vrows * 3 * hd),
            super::rand(rng, b * s.action * 3 * hd),
            super::rand(rng, b * s.cond * 2 * hd),
            super::rand(rng, b * s.vl_max * 3 * hd),
            super::rand(rng, 2 * b * vrows * 2 * hd),
        ];
        let mask: Vec<Vec<bool>> = (0..b)
            .map(|_| {
                // Text prefix, an image block, a text suffix (like Qwen3-VL).
                let a = rng.below(s.vl_max + 1);
                let c = a + rng.below(s.vl_max + 1 - a);
                (0..s.vl_max).map(|i| i >= a && i < c).collect()
            })
            .collect();
        let out_rows = b * (vrows + s.action + s.vl_max);
        let stream = |name: &str,
                      input: usize,
                      row0: usize,
                      sample_rows: usize,
                      rows: Vec<usize>,
                      src,
                      o_row0| Stream {
            name: name.into(),
            input,
            q_base: row0 * 3 * hd,
            k_base: row0 * 3 * hd + hd,
            v_base: row0 * 3 * hd + 2 * hd,
            ld: 3 * hd,
            sample_rows,
            rows,
            width: hd,
            source: Some(Source::id(src)),
            row_sources: None,
            o_base: o_row0 * hd,
            o_ld: hd,
            inject_row0: 0,
            q_place: None,
        };
        let mut cond = stream(
            "condition",
            VIDEO,
            0,
            vrows,
            vec![s.cond; b],
            Source::Condition,
            0,
        );
        if cond_cached {
            // Keys from the cache; queries (if any) still from input 0.
            cond.input = COND_CACHE;
            cond.k_base = 0;
            cond.v_base = hd;
            cond.ld = 2 * hd;
            cond.sample_rows = s.cond;
        }
        let mut future = stream(
            "future",
            VIDEO,
            s.cond,
            vrows,
            vec![s.future; b],
            Source::Future,
            s.cond,
        );
        future.o_base = s.cond * hd;
        let action = stream(
            "action",
            ACTION,
            0,
            s.action,
            vec![s.action; b],
            Source::Action,
            b * vrows,
        );
        let mut vl = stream(
            "vl",
            VL,
            0,
            s.vl_max,
            s.vl.clone(),
            Source::VlText,
            b * (vrows + s.action),
        );
        vl.row_sources = Some(vl_row_sources(&mask));
        Scenario {
            s,
            inputs,
            streams: vec![cond, future, action, vl],
            out_len: out_rows * hd,
        }
    }

    pub fn inject(&self) -> Inject {
        Inject {
            sources: Source::Future.bit(),
            base: 0,
            step_stride: self.s.batch
                * (self.s.cond + self.s.future)
                * 2
                * self.s.heads
                * self.s.head_dim,
            ld: 2 * self.s.heads * self.s.head_dim,
        }
    }
}

/// Run one attention call with each of `strategies` on the GPU and on the CPU
/// (on inputs rounded to f16 when `round_f16`: what the matrix units read)
/// and compare outputs (to `tol`) and telemetry; returns the GPU telemetry
/// per segment and the worst absolute output error.
#[allow(clippy::too_many_arguments)]
pub fn compare_call(
    ctx: &Context,
    sc: &Scenario,
    segs: &[QuerySeg],
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    gpu_slots: &[Vec<f32>],
    label: &str,
    k: &Kernels,
) -> (Vec<[f64; 5]>, f32) {
    let (heads, d) = (sc.s.heads, sc.s.head_dim);
    let hd = heads * d;
    let input_len: [usize; 5] = std::array::from_fn(|i| sc.inputs[i].len());
    let tl = TileList::build(segs, hd, &input_len).unwrap_or_else(|e| panic!("{label}: {e}"));
    let tensors: Vec<Tensor> = gpu_slots
        .iter()
        .enumerate()
        .map(|(i, v)| ctx.upload_f32(&format!("input{i}"), &[v.len()], v).unwrap())
        .collect();
    let sentinel = vec![-7.0f32; sc.out_len];
    let mut want = sentinel.clone();
    let rounded: Vec<Vec<f32>> = sc
        .inputs
        .iter()
        .map(|v| {
            if k.round_f16 {
                quantize(v, Dtype::F16)
            } else {
                v.clone()
            }
        })
        .collect();
    let host: [&[f32]; 5] = std::array::from_fn(|i| &rounded[i][..]);
    let tel_want = attention_cpu(host, segs, heads, d, hide_mask, inject, step, &mut want);
    let qt = ctx
        .upload_u32("qtiles", &[tl.qtiles.len().max(1)], &pad(&tl.qtiles))
        .unwrap();
    let kt = ctx
        .upload_u32("ktiles", &[tl.ktiles.len().max(1)], &pad(&tl.ktiles))
        .unwrap();
    let tel_len = tl.tel_len(heads).max(1);
    let stepb = ctx.upload_u32("step", &[1], &[step as u32]).unwrap();
    let mut tel_got = Vec::new();
    let mut worst = 0.0f32;
    for &strategy in &k.strategies {
        let out_dt = if k.out_f16 { Dtype::F16 } else { Dtype::F32 };
        let out = ctx.upload("out", &[sc.out_len], out_dt, &sentinel).unwrap();
        let tel = ctx.zeros("tel", &[2 * tel_len], Dtype::F32).unwrap();
        let args = AttentionArgs {
            label,
            heads,
            head_dim: d,
            inputs: std::array::from_fn(|i| Some(&tensors[i])),
            out: &out,
            qtiles: &qt,
            ktiles: &kt,
            n_qtiles: tl.n_qtiles,
            telemetry: Some(TelemetryOut {
                buffer: &tel,
                base: 0,
                step_stride: tel_len,
            }),
            step: Some(&stepb),
            hide_mask,
            inject,
            kv_f16: false,
            split_steered: false,
            strategy,
        };
        let view = k.lanes.map(|l| super::gpu::Lanes::new(ctx, l));
        let gpu: &dyn ewam::kernels::Gpu = match &view {
            Some(v) => v,
            None => ctx,
        };
        let dispatches =
            attention_gpu(gpu, &args).unwrap_or_else(|e| panic!("{label} {strategy:?}: {e}"));
        ctx.run(label, &dispatches).unwrap();
        let got = ctx.download(&out).unwrap();
        let tel_all = ctx.download(&tel).unwrap();
        tel_got = tl.reduce_telemetry(&tel_all[step * tel_len..], heads);
        let r = if k.out_f16 {
            let tol = Tolerance::new(k.tol.rtol.max(1e-3), k.tol.atol);
            tol.compare(&got, &quantize(&want, Dtype::F16))
        } else {
            k.tol.compare(&got, &want)
        };
        worst = worst.max(r.worst_abs);
        assert!(r.ok, "{label} {strategy:?} {:?}: {r}", sc.s);
        for (i, (g, w)) in tel_got.iter().zip(&tel_want).enumerate() {
            for s in 0..5 {
                let denom = (segs[i].rows * heads).max(1) as f64;
                assert!(
                    (g[s] - w[s]).abs() / denom < 1e-5,
                    "{label} {strategy:?}: telemetry of {} source {s}: gpu {} cpu {}",
                    segs[i].name,
                    g[s],
                    w[s]
                );
            }
        }
    }
    (tel_got, worst)
}

/// A random scenario of `batch` samples at head_dim `d` (condition cached)
/// and the per-step query segments of the engine's joint attention (future
/// and action queries, isolated condition, telemetry).
pub fn per_step_scenario(
    rng: &mut SplitMix64,
    batch: usize,
    d: usize,
) -> (Scenario, Vec<QuerySeg>) {
    let s = random_sizes(rng, batch, d);
    let sc = Scenario::new(rng, s, true);
    let segs = joint_segments(
        &sc.streams,
        &["future", "action"],
        &spec(false),
        batch,
        true,
    )
    .unwrap();
    (sc, segs)
}

/// EWAM's visibility table (the engine's joint attention); `full`: the
/// condition frame reads the future too.
pub fn spec(full: bool) -> Visibility {
    table(if full { Mask::Full } else { Mask::Isolated })
}

pub fn pad(v: &[u32]) -> Vec<u32> {
    if v.is_empty() {
        vec![0]
    } else {
        v.to_vec()
    }
}

pub fn random_sizes(rng: &mut SplitMix64, batch: usize, head_dim: usize) -> Sizes {
    let vl_max = 1 + rng.below(40);
    // Sample 0 gets an empty VL segment in odd batches, sample 1 a single token.
    let vl = (0..batch)
        .map(|b| match b {
            0 if batch % 2 == 1 => 0,
            1 => 1,
            _ => 1 + rng.below(vl_max),
        })
        .collect();
    Sizes {
        batch,
        heads: 1 + rng.below(3),
        head_dim,
        cond: 1 + rng.below(20),
        future: 1 + rng.below(40),
        action: [1, 15, 17, 21][rng.below(4)],
        vl_max,
        vl,
    }
}
