//! The Euler step of both flows in one dispatch, with real-time chunking.
//!
//! `x_v += (sigma_v_next - sigma_v) v_v` over the future video latent (flat,
//! latent layout) and `x_a += (sigma_a_next - sigma_a) v_a` over the action
//! chunk `[B, chunk, action_dim]` (SPEC section 7). The sigmas are read from
//! a small f32 storage buffer `[sigma_v, sigma_v_next, sigma_a,
//! sigma_a_next]`, so one recorded dispatch serves every step once the
//! executor has copied the step's sigmas in.
//!
//! Real-time chunking of the action chunk ([`Rtc`]), prefix `Y [B, chunk,
//! action_dim]`, delay `d` per sample:
//! - `Inpaint`: after the update `x[:d] = Y[:d]` (rows i < d of the sample's
//!   chunk), so the next step starts from the prefix and the output ends on
//!   it. The executor sets `x[:d] = Y[:d]` once before the first step (e.g.
//!   with `copy_rows`) and gives those tokens time 0.
//! - `Guided`: before the update `x0_hat = x - sigma_a v`,
//!   `e = W_i (Y - x0_hat)`, `v <- v - w(sigma_a) e` with
//!   `w(s) = min(beta, ((1 - s)^2 + s^2) / ((1 - s) s))`, `w = beta` at
//!   `s = 1` (and at `s = 0`, the formula's limit), and the soft mask
//!   `W [B, chunk]` from [`rtc_soft_mask`], computed on the host.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Bound, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Tolerance of [`flow_step_gpu`] against [`flow_step_cpu`] (f64): the
/// update is one or two f32 roundings on values of magnitude ~1-3 (worst
/// measured on llvmpipe 2.4e-7); the guided path adds the guidance weight
/// (a 2.5-ulp division) times a unit-scale error. 2e-6 relative / absolute
/// is above that with margin; a wrong sigma, row or sample is off by O(0.1).
pub const TOLERANCE: Tolerance = Tolerance::new(2e-6, 2e-6);

/// Threads per workgroup (one thread per element of either flow).
///
/// Passed to `shaders/flow.wgsl` as its `WG` override (every entry point
/// has `@workgroup_size(WG, 1, 1)`); the grid is sized by it.
pub const WG: u32 = 64;

/// Real-time chunking of the action chunk.
#[derive(Debug, Clone, Copy)]
pub enum Rtc<'a> {
    None,
    /// `delay`: u32 `[B]`; `prefix`: f32 `[B, chunk, action_dim]`.
    Inpaint {
        delay: &'a Tensor,
        prefix: &'a Tensor,
    },
    /// `weights`: f32 soft mask `[B, chunk]` ([`rtc_soft_mask`] per sample);
    /// `prefix`: f32 `[B, chunk, action_dim]`; `beta`: the guidance cap.
    Guided {
        weights: &'a Tensor,
        prefix: &'a Tensor,
        beta: f32,
    },
}

/// CPU form of [`Rtc`].
#[derive(Debug, Clone, Copy)]
pub enum RtcCpu<'a> {
    None,
    Inpaint {
        delay: &'a [u32],
        prefix: &'a [f32],
    },
    Guided {
        weights: &'a [f32],
        prefix: &'a [f32],
        beta: f32,
    },
}

/// Everything a flow-step launch needs.
#[derive(Debug, Clone, Copy)]
pub struct FlowStepArgs<'a> {
    pub label: &'a str,
    /// f32 future video latent, updated in place (all its elements).
    pub x_video: &'a Tensor,
    /// f32 video velocity, same element count.
    pub v_video: &'a Tensor,
    /// f32 action chunk `[batch, chunk, action_dim]`, updated in place.
    pub x_action: &'a Tensor,
    /// f32 action velocity, same element count.
    pub v_action: &'a Tensor,
    pub batch: usize,
    pub chunk: usize,
    pub action_dim: usize,
    /// f32 `[sigma_v, sigma_v_next, sigma_a, sigma_a_next]`.
    pub sigmas: &'a Tensor,
    pub rtc: Rtc<'a>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    n_v: u32,
    n_a: u32,
    chunk: u32,
    action_dim: u32,
    xv_off: u32,
    vv_off: u32,
    xa_off: u32,
    va_off: u32,
    sig_off: u32,
    delay_off: u32,
    y_off: u32,
    w_off: u32,
    beta: f32,
    _pad: [u32; 3],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// Validate arguments and build the one dispatch of a flow step.
pub fn flow_step_gpu(gpu: &dyn Gpu, a: &FlowStepArgs<'_>) -> Result<Dispatch> {
    let kname = format!("flow_step `{}`", a.label);
    let k_ = kname.as_str();
    let (n_v, n_a) = check_flows(k_, a)?;
    let mut read = vec![
        ("v_video", a.v_video),
        ("v_action", a.v_action),
        ("sigmas", a.sigmas),
    ];
    let (mode, beta) = check_rtc(k_, a, n_a, &mut read)?;
    check_written(k_, a, n_v, n_a, &read)?;

    let xvb = bind_storage(gpu, k_, "x_video", a.x_video)?;
    let vvb = bind_storage(gpu, k_, "v_video", a.v_video)?;
    let xab = bind_storage(gpu, k_, "x_action", a.x_action)?;
    let vab = bind_storage(gpu, k_, "v_action", a.v_action)?;
    let sb = bind_storage(gpu, k_, "sigmas", a.sigmas)?;
    let (db, yb, wb) = bind_rtc(gpu, k_, a.rtc)?;
    let total = n_v + n_a;
    let params = Params {
        n_v: u32_of(k_, "x_video", n_v)?,
        n_a: u32_of(k_, "x_action", n_a)?,
        chunk: u32_of(k_, "chunk", a.chunk)?,
        action_dim: u32_of(k_, "action_dim", a.action_dim)?,
        xv_off: xvb.elem_offset,
        vv_off: vvb.elem_offset,
        xa_off: xab.elem_offset,
        va_off: vab.elem_offset,
        sig_off: sb.elem_offset,
        delay_off: db.as_ref().map_or(0, |b| b.elem_offset),
        y_off: yb.as_ref().map_or(0, |b| b.elem_offset),
        w_off: wb.as_ref().map_or(0, |b| b.elem_offset),
        beta,
        _pad: [0; 3],
    };
    u32_of(k_, "x_video + x_action", total)?;
    let label = format!("flow_step:{}", a.label);
    let groups = gpu::grid(gpu, k_, "x_video + x_action", total.div_ceil(WG as usize))?;
    let ub = gpu::uniform(gpu, &label, &params);
    let dummy = gpu.dummy();
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Flow,
            key: PipelineKey::new(&shaders::FLOW, "flow_step")
                .with("WG", WG)
                .with("MODE", mode),
            workgroups: groups,
            flops: 2 * total as u64 + if mode == 2 { 6 * n_a as u64 } else { 0 },
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![
                (1, xvb.resource()),
                (2, vvb.resource()),
                (3, xab.resource()),
                (4, vab.resource()),
                (5, sb.resource()),
                (6, gpu::resource_or(&db, dummy)),
                (7, gpu::resource_or(&yb, dummy)),
                (8, gpu::resource_or(&wb, dummy)),
            ],
        },
    )
}

/// The action chunk's shape in errors: `[batch, chunk, action_dim]`.
fn action_shape(a: &FlowStepArgs<'_>) -> String {
    format!("[{}, {}, {}]", a.batch, a.chunk, a.action_dim)
}

/// Check the dtypes and sizes of both flows and the sigmas; returns the
/// element counts `(n_v, n_a)` of the video and action flows.
fn check_flows(k_: &str, a: &FlowStepArgs<'_>) -> Result<(usize, usize)> {
    for (name, t) in [
        ("x_video", a.x_video),
        ("v_video", a.v_video),
        ("x_action", a.x_action),
        ("v_action", a.v_action),
        ("sigmas", a.sigmas),
    ] {
        t.expect_dtype(k_, name, &[Dtype::F32])?;
    }
    let n_v = a.x_video.numel();
    if a.v_video.numel() != n_v {
        return Err(Error::shape(
            k_,
            "v_video",
            format!("{:?} ({n_v} elements, as x_video)", a.x_video.shape),
            &a.v_video.shape,
        ));
    }
    if a.batch == 0 || a.chunk == 0 || a.action_dim == 0 {
        return Err(Error::arg(
            k_,
            "batch, chunk, action_dim",
            "must all be > 0",
        ));
    }
    let n_a = a.batch * a.chunk * a.action_dim;
    let want_a = action_shape(a);
    for (name, t) in [("x_action", a.x_action), ("v_action", a.v_action)] {
        if t.numel() != n_a {
            return Err(Error::shape(k_, name, want_a.clone(), &t.shape));
        }
    }
    a.sigmas.expect_len(k_, "sigmas", 4)?;
    Ok((n_v, n_a))
}

/// Check the RTC tensors (adding them to `read`); returns the shader's
/// `MODE` (0 none, 1 inpaint, 2 guided) and the guidance cap `beta`.
fn check_rtc<'t>(
    k_: &str,
    a: &FlowStepArgs<'t>,
    n_a: usize,
    read: &mut Vec<(&'static str, &'t Tensor)>,
) -> Result<(u32, f32)> {
    match a.rtc {
        Rtc::None => Ok((0u32, 0.0f32)),
        Rtc::Inpaint { delay, prefix } => {
            delay.expect_dtype(k_, "rtc.delay", &[Dtype::U32])?;
            delay.expect_len(k_, "rtc.delay", a.batch)?;
            check_prefix(k_, a, prefix, n_a)?;
            read.push(("rtc.delay", delay));
            read.push(("rtc.prefix", prefix));
            Ok((1, 0.0))
        }
        Rtc::Guided {
            weights,
            prefix,
            beta,
        } => {
            weights.expect_dtype(k_, "rtc.weights", &[Dtype::F32])?;
            if weights.numel() != a.batch * a.chunk {
                return Err(Error::shape(
                    k_,
                    "rtc.weights",
                    format!("[{}, {}]", a.batch, a.chunk),
                    &weights.shape,
                ));
            }
            check_prefix(k_, a, prefix, n_a)?;
            if !(beta.is_finite() && beta >= 0.0) {
                return Err(Error::arg(
                    k_,
                    "rtc.beta",
                    format!("{beta} is not a finite non-negative number"),
                ));
            }
            read.push(("rtc.weights", weights));
            read.push(("rtc.prefix", prefix));
            Ok((2, beta))
        }
    }
}

/// Check the RTC prefix: f32 with the action chunk's `n_a` elements.
fn check_prefix(k_: &str, a: &FlowStepArgs<'_>, prefix: &Tensor, n_a: usize) -> Result<()> {
    prefix.expect_dtype(k_, "rtc.prefix", &[Dtype::F32])?;
    if prefix.numel() != n_a {
        return Err(Error::shape(
            k_,
            "rtc.prefix",
            action_shape(a),
            &prefix.shape,
        ));
    }
    Ok(())
}

/// Check that the two flows written in place alias none of the tensors in
/// `read` and do not overlap each other.
fn check_written(
    k_: &str,
    a: &FlowStepArgs<'_>,
    n_v: usize,
    n_a: usize,
    read: &[(&str, &Tensor)],
) -> Result<()> {
    gpu::check_no_alias(
        k_,
        &[("x_video", a.x_video), ("x_action", a.x_action)],
        read,
    )?;
    if std::sync::Arc::ptr_eq(&a.x_video.buffer, &a.x_action.buffer) {
        let (v0, v1) = (a.x_video.offset, a.x_video.offset + 4 * n_v as u64);
        let (a0, a1) = (a.x_action.offset, a.x_action.offset + 4 * n_a as u64);
        if n_v > 0 && v0 < a1 && a0 < v1 {
            return Err(Error::arg(
                k_,
                "x_action",
                "overlaps `x_video` in their shared buffer",
            ));
        }
    }
    Ok(())
}

/// Bind the RTC tensors: `(delay, prefix, weights)`, each where the mode
/// has it.
fn bind_rtc(
    gpu: &dyn Gpu,
    k_: &str,
    rtc: Rtc<'_>,
) -> Result<(Option<Bound>, Option<Bound>, Option<Bound>)> {
    Ok(match rtc {
        Rtc::None => (None, None, None),
        Rtc::Inpaint { delay, prefix } => (
            Some(bind_storage(gpu, k_, "rtc.delay", delay)?),
            Some(bind_storage(gpu, k_, "rtc.prefix", prefix)?),
            None,
        ),
        Rtc::Guided {
            weights, prefix, ..
        } => (
            None,
            Some(bind_storage(gpu, k_, "rtc.prefix", prefix)?),
            Some(bind_storage(gpu, k_, "rtc.weights", weights)?),
        ),
    })
}

/// The guidance weight `min(beta, ((1 - s)^2 + s^2) / ((1 - s) s))`, `beta`
/// at `s = 1` and at `s = 0` (f64).
pub fn guidance_weight(sigma: f64, beta: f64) -> f64 {
    if sigma >= 1.0 || sigma <= 0.0 {
        return beta;
    }
    let q = 1.0 - sigma;
    beta.min((q * q + sigma * sigma) / (q * sigma))
}

/// The RTC soft mask of one sample (SPEC section 7): for chunk `H`,
/// execution horizon `s` and delay `d`, `W_i = 1` for `i < d`,
/// `c_i (e^c_i - 1) / (e - 1)` with `c_i = (H - s - i) / (H - s - d + 1)` for
/// `d <= i < H - s`, and 0 beyond. A delay of at least `H - s` leaves no
/// middle band (ones, then zeros); a delay of at least `H` is all ones.
pub fn rtc_soft_mask(chunk: usize, horizon: usize, delay: usize) -> Vec<f32> {
    rtc_soft_mask_f64(chunk, horizon, delay)
        .into_iter()
        .map(|w| w as f32)
        .collect()
}

/// [`rtc_soft_mask`] in f64 (the CPU reference's weights).
pub fn rtc_soft_mask_f64(chunk: usize, horizon: usize, delay: usize) -> Vec<f64> {
    let hs = chunk as i64 - horizon as i64; // H - s
    let d = delay as i64;
    (0..chunk as i64)
        .map(|i| {
            if i < d {
                1.0
            } else if i < hs {
                let c = (hs - i) as f64 / (hs - d + 1) as f64;
                c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// Plain CPU reference of [`flow_step_gpu`] (f64 inside).
#[allow(clippy::too_many_arguments)]
pub fn flow_step_cpu(
    x_v: &mut [f32],
    v_v: &[f32],
    x_a: &mut [f32],
    v_a: &[f32],
    sigmas: [f32; 4],
    chunk: usize,
    action_dim: usize,
    rtc: RtcCpu<'_>,
) {
    let s = sigmas.map(|v| v as f64);
    for (x, &v) in x_v.iter_mut().zip(v_v) {
        *x = (*x as f64 + (s[1] - s[0]) * v as f64) as f32;
    }
    let dt = s[3] - s[2];
    for k in 0..x_a.len() {
        let row = k / action_dim;
        let (b, i) = (row / chunk, row % chunk);
        let x = x_a[k] as f64;
        let mut v = v_a[k] as f64;
        if let RtcCpu::Guided {
            weights,
            prefix,
            beta,
        } = rtc
        {
            let x0 = x - s[2] * v;
            let e = weights[row] as f64 * (prefix[k] as f64 - x0);
            v -= guidance_weight(s[2], beta as f64) * e;
        }
        let mut out = x + dt * v;
        if let RtcCpu::Inpaint { delay, prefix } = rtc {
            if i < delay[b] as usize {
                out = prefix[k] as f64;
            }
        }
        x_a[k] = out as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soft_mask_typical() {
        // H = 16, s = 5, d = 3: ones for i < 3, decaying band 3..11, zeros 11..16.
        let w = rtc_soft_mask(16, 5, 3);
        assert_eq!(w.len(), 16);
        assert!(w[..3].iter().all(|&v| v == 1.0));
        assert!(w[11..].iter().all(|&v| v == 0.0));
        let band = &w[3..11];
        assert!(band.windows(2).all(|p| p[0] > p[1]), "{band:?}");
        assert!(band.iter().all(|&v| v > 0.0 && v < 1.0));
        // i = d: c = (H-s-d)/(H-s-d+1) = 8/9.
        let c = 8.0f64 / 9.0;
        let want = c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0);
        assert!((w[3] as f64 - want).abs() < 1e-7);
        // Last band element: c = 1/9.
        let c = 1.0f64 / 9.0;
        let want = c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0);
        assert!((w[10] as f64 - want).abs() < 1e-7);
    }

    /// d = 0: no hard prefix; the band starts at i = 0 with c_0 = (H-s)/(H-s+1).
    #[test]
    fn soft_mask_zero_delay() {
        let w = rtc_soft_mask(16, 5, 0);
        let c = 11.0f64 / 12.0;
        let want = c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0);
        assert!((w[0] as f64 - want).abs() < 1e-7);
        assert!(w[0] < 1.0);
        assert!(w[11..].iter().all(|&v| v == 0.0));
    }

    /// H - s <= d: ones up to d, zeros after, no band (and no division by 0
    /// at d = H - s + 1).
    #[test]
    fn soft_mask_delay_past_the_horizon() {
        for d in [11, 12, 13] {
            let w = rtc_soft_mask(16, 5, d);
            for (i, &v) in w.iter().enumerate() {
                assert_eq!(v, if i < d { 1.0 } else { 0.0 }, "d = {d}, i = {i}");
            }
        }
        assert!(rtc_soft_mask(16, 5, 40).iter().all(|&v| v == 1.0));
        // A horizon longer than the chunk leaves only the hard prefix.
        assert_eq!(rtc_soft_mask(4, 9, 1), vec![1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn guidance_weight_is_capped_and_finite_at_the_ends() {
        assert_eq!(guidance_weight(1.0, 5.0), 5.0);
        assert_eq!(guidance_weight(0.0, 5.0), 5.0);
        // s = 0.5: (0.25 + 0.25) / 0.25 = 2.
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.99, 5.0), 5.0);
    }
}
