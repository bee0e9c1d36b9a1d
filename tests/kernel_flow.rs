//! The flow step on the adapter against the f64 CPU reference, run as the
//! executor will: one dispatch recorded once and replayed for every step of
//! the SPEC section 7 schedules after the step's sigmas and velocities are
//! written, for plain, inpainting and guided RTC, several batch sizes,
//! per-sample delays including 0 and past the horizon, and video lengths
//! around the workgroup size.

mod common;

use common::expect_err;

use ewam::kernels::flow::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;
use ewam::Context;

/// sigma_j = shift u_j / (1 + (shift - 1) u_j), u_j = 1 - j / N.
fn schedule(n: usize, shift: f64) -> Vec<f32> {
    (0..=n)
        .map(|j| {
            let u = 1.0 - j as f64 / n as f64;
            (shift * u / (1.0 + (shift - 1.0) * u)) as f32
        })
        .collect()
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Plain,
    Inpaint,
    Guided,
}

#[derive(Clone, Copy, Debug)]
struct Case {
    n_v: usize,
    batch: usize,
    chunk: usize,
    action_dim: usize,
    mode: Mode,
    /// x_video and x_action as two views of one buffer.
    shared_x: bool,
}

fn run(ctx: &Context, seed: u64, c: Case, steps: usize) -> f32 {
    let mut rng = SplitMix64::new(seed);
    let n_a = c.batch * c.chunk * c.action_dim;
    let horizon = 5.min(c.chunk - 1);
    // Per-sample delays: 0, inside the band, past H - s (cycled over samples).
    let delays: Vec<u32> = (0..c.batch)
        .map(|b| [0, 3, (c.chunk - horizon + 1) as u32][b % 3].min(c.chunk as u32))
        .collect();
    let weights: Vec<f32> = delays
        .iter()
        .flat_map(|&d| rtc_soft_mask(c.chunk, horizon, d as usize))
        .collect();
    let prefix = common::rand(&mut rng, n_a);
    let beta = 5.0f32;

    let mut xv = rng.normals(c.n_v);
    let mut xa = rng.normals(n_a);
    let (xvt, xat) = if c.shared_x {
        let mut both = xv.clone();
        both.extend_from_slice(&[0.0; 3]);
        let pad = both.len();
        both.extend_from_slice(&xa);
        let t = ctx.upload_f32("x", &[both.len()], &both).unwrap();
        (
            t.slice(0, &[c.n_v], "x_video").unwrap(),
            t.slice(pad, &[c.batch, c.chunk, c.action_dim], "x_action")
                .unwrap(),
        )
    } else {
        (
            ctx.upload_f32("x_video", &[c.n_v], &xv).unwrap(),
            ctx.upload_f32("x_action", &[c.batch, c.chunk, c.action_dim], &xa)
                .unwrap(),
        )
    };
    let vvt = ctx.zeros("v_video", &[c.n_v], Dtype::F32).unwrap();
    let vat = ctx
        .zeros("v_action", &[c.batch, c.chunk, c.action_dim], Dtype::F32)
        .unwrap();
    let sigt = ctx.zeros("sigmas", &[4], Dtype::F32).unwrap();
    let dt = ctx.upload_u32("rtc.delay", &[c.batch], &delays).unwrap();
    let yt = ctx
        .upload_f32("rtc.prefix", &[c.batch, c.chunk, c.action_dim], &prefix)
        .unwrap();
    let wt = ctx
        .upload_f32("rtc.weights", &[c.batch, c.chunk], &weights)
        .unwrap();
    let rtc = match c.mode {
        Mode::Plain => Rtc::None,
        Mode::Inpaint => Rtc::Inpaint {
            delay: &dt,
            prefix: &yt,
        },
        Mode::Guided => Rtc::Guided {
            weights: &wt,
            prefix: &yt,
            beta,
        },
    };
    let a = FlowStepArgs {
        label: "test",
        x_video: &xvt,
        v_video: &vvt,
        x_action: &xat,
        v_action: &vat,
        batch: c.batch,
        chunk: c.chunk,
        action_dim: c.action_dim,
        sigmas: &sigt,
        rtc,
    };
    // Recorded once, replayed every step.
    let d = flow_step_gpu(ctx, &a).unwrap_or_else(|e| panic!("{c:?}: {e}"));
    let (sv, sa) = (schedule(steps, 5.0), schedule(steps, 1.0));
    let mut worst = 0.0f32;
    for j in 0..steps {
        let sigmas = [sv[j], sv[j + 1], sa[j], sa[j + 1]];
        let v_v = rng.normals(c.n_v);
        let v_a = rng.normals(n_a);
        ctx.write_bytes(&sigt, bytemuck::cast_slice(&sigmas))
            .unwrap();
        ctx.write_bytes(&vvt, bytemuck::cast_slice(&v_v)).unwrap();
        ctx.write_bytes(&vat, bytemuck::cast_slice(&v_a)).unwrap();
        ctx.run("flow step", std::slice::from_ref(&d)).unwrap();
        let rtc_cpu = match c.mode {
            Mode::Plain => RtcCpu::None,
            Mode::Inpaint => RtcCpu::Inpaint {
                delay: &delays,
                prefix: &prefix,
            },
            Mode::Guided => RtcCpu::Guided {
                weights: &weights,
                prefix: &prefix,
                beta,
            },
        };
        flow_step_cpu(
            &mut xv,
            &v_v,
            &mut xa,
            &v_a,
            sigmas,
            c.chunk,
            c.action_dim,
            rtc_cpu,
        );
        let got_v = ctx.download(&xvt).unwrap();
        let got_a = ctx.download(&xat).unwrap();
        for (what, got, want) in [("video", &got_v, &xv), ("action", &got_a, &xa)] {
            let r = TOLERANCE.compare(got, want);
            assert!(r.ok, "{c:?} step {j} (sigmas {sigmas:?}) {what}: {r}");
            worst = worst.max(r.worst_abs);
        }
        // Keep the comparison per step: continue from the GPU's state.
        xv = got_v;
        xa = got_a;
    }
    if c.mode == Mode::Inpaint {
        let per = c.chunk * c.action_dim;
        for (b, &d) in delays.iter().enumerate() {
            let (o, n) = (b * per, d as usize * c.action_dim);
            assert_eq!(
                xa[o..o + n],
                prefix[o..o + n],
                "inpainted prefix of sample {b}"
            );
        }
    }
    worst
}

#[test]
fn flow_step_matches_cpu_over_a_schedule() {
    let Some(ctx) = common::ctx() else { return };
    let wg = WG as usize;
    let mut seed = 10;
    let mut worst = 0.0f32;
    let mut count = 0;
    for mode in [Mode::Plain, Mode::Inpaint, Mode::Guided] {
        for (i, &n_v) in [1, wg - 1, wg + 1, 4607].iter().enumerate() {
            for (j, &batch) in [1, 3].iter().enumerate() {
                let c = Case {
                    n_v,
                    batch,
                    chunk: 16,
                    action_dim: [1, 7, 16][(i + j) % 3],
                    mode,
                    shared_x: (i + j) % 2 == 1,
                };
                seed += 1;
                worst = worst.max(run(ctx, seed, c, 10));
                count += 1;
            }
        }
    }
    eprintln!("flow_step: {count} cases x 10 steps pass, worst abs error {worst:.2e}");
}

/// A short chunk whose horizon covers it: the guided band is empty.
#[test]
fn flow_step_small_chunks() {
    let Some(ctx) = common::ctx() else { return };
    for (i, mode) in [Mode::Inpaint, Mode::Guided].into_iter().enumerate() {
        for chunk in [2, 3] {
            let c = Case {
                n_v: 5,
                batch: 4,
                chunk,
                action_dim: 3,
                mode,
                shared_x: false,
            };
            run(ctx, 100 + i as u64 + chunk as u64, c, 4);
        }
    }
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn flow_step_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let xv = ctx.zeros("xv", &[10], Dtype::F32).unwrap();
    let vv = ctx.zeros("vv", &[10], Dtype::F32).unwrap();
    let vv9 = ctx.zeros("vv9", &[9], Dtype::F32).unwrap();
    let xa = ctx.zeros("xa", &[2, 4, 3], Dtype::F32).unwrap();
    let va = ctx.zeros("va", &[2, 4, 3], Dtype::F32).unwrap();
    let sig = ctx.zeros("sig", &[4], Dtype::F32).unwrap();
    let sig3 = ctx.zeros("sig3", &[3], Dtype::F32).unwrap();
    let delay_f = ctx.zeros("delay_f", &[2], Dtype::F32).unwrap();
    let delay = ctx.zeros("delay", &[2], Dtype::U32).unwrap();
    let prefix = ctx.zeros("prefix", &[2, 4, 3], Dtype::F32).unwrap();
    let w_bad = ctx.zeros("w_bad", &[2, 3], Dtype::F32).unwrap();
    let w = ctx.zeros("w", &[2, 4], Dtype::F32).unwrap();
    let base = FlowStepArgs {
        label: "bad",
        x_video: &xv,
        v_video: &vv,
        x_action: &xa,
        v_action: &va,
        batch: 2,
        chunk: 4,
        action_dim: 3,
        sigmas: &sig,
        rtc: Rtc::None,
    };
    assert!(flow_step_gpu(ctx, &base).is_ok());
    let mut a = base;
    a.v_video = &vv9;
    expect_err(flow_step_gpu(ctx, &a), &["flow_step `bad`", "`v_video`"]);
    let mut a = base;
    a.chunk = 5;
    expect_err(flow_step_gpu(ctx, &a), &["`x_action`", "[2, 5, 3]"]);
    let mut a = base;
    a.sigmas = &sig3;
    expect_err(flow_step_gpu(ctx, &a), &["`sigmas`", "at least 4"]);
    let mut a = base;
    a.rtc = Rtc::Inpaint {
        delay: &delay_f,
        prefix: &prefix,
    };
    expect_err(flow_step_gpu(ctx, &a), &["`rtc.delay`", "f32"]);
    a.rtc = Rtc::Inpaint {
        delay: &delay,
        prefix: &w,
    };
    expect_err(flow_step_gpu(ctx, &a), &["`rtc.prefix`", "[2, 4, 3]"]);
    a.rtc = Rtc::Guided {
        weights: &w_bad,
        prefix: &prefix,
        beta: 5.0,
    };
    expect_err(flow_step_gpu(ctx, &a), &["`rtc.weights`", "[2, 4]"]);
    a.rtc = Rtc::Guided {
        weights: &w,
        prefix: &prefix,
        beta: f32::NAN,
    };
    expect_err(flow_step_gpu(ctx, &a), &["`rtc.beta`"]);
    // The velocity inside the latent's buffer: a read/write usage conflict.
    let both = ctx.zeros("both", &[20], Dtype::F32).unwrap();
    let mut a = base;
    let (x_in, v_in) = (
        both.slice(0, &[10], "x").unwrap(),
        both.slice(10, &[10], "v").unwrap(),
    );
    a.x_video = &x_in;
    a.v_video = &v_in;
    expect_err(
        flow_step_gpu(ctx, &a),
        &["`v_video`", "shares a buffer with the output `x_video`"],
    );
    // Both latents in one buffer is fine unless they overlap.
    let xs = ctx.zeros("xs", &[40], Dtype::F32).unwrap();
    let mut a = base;
    let (xv_in, xa_in) = (
        xs.slice(0, &[10], "x_v").unwrap(),
        xs.slice(8, &[2, 4, 3], "x_a").unwrap(),
    );
    a.x_video = &xv_in;
    a.x_action = &xa_in;
    expect_err(
        flow_step_gpu(ctx, &a),
        &["`x_action`", "overlaps `x_video`"],
    );
}
