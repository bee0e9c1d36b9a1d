//! Flow-matching schedule and real-time chunking (SPEC section 7).
//!
//! Convention: `x_sigma = (1 - sigma) x + sigma eps`, velocity `u = eps - x`,
//! sigma = 1 is noise. For N steps and a stream's `shift`:
//!
//! ```text
//! u_j     = 1 - j/N                                  j = 0..N
//! sigma_j = shift u_j / (1 + (shift - 1) u_j)
//! step j:   evaluate at sigma_j,  x <- x + (sigma_{j+1} - sigma_j) v_hat
//! ```
//!
//! Video (shift 5) and action (shift 1) each follow their own schedule in the
//! same forward passes; the model sees timestep `t = 1000 sigma`.
//!
//! RTC with prefix `Y`, delay `d`, execution horizon `s`, chunk `H`:
//! - `inpaint`: before every step `x[:d] = Y[:d]`, those tokens get t = 0,
//!   and the output prefix is `Y[:d]`;
//! - `guided`: `x0_hat = x - sigma_j v_hat`, `v_hat <- v_hat - w(sigma_j) W (Y - x0_hat)`
//!   row-wise, with `w(sigma) = min(beta, ((1-sigma)^2 + sigma^2) / ((1-sigma) sigma))`
//!   (beta at sigma = 1) and the soft mask
//!   `W_i = 1 (i < d)`, `c_i (e^{c_i} - 1) / (e - 1)` with `c_i = (H-s-i)/(H-s-d+1)`
//!   for `d <= i < H-s`, `0` beyond.
//!
//! All functions here are pure and in f64; the CPU reference and the GPU
//! executor both use them.

use crate::{Error, Result};

/// The N + 1 noise levels `sigma_0 = 1 > ... > sigma_N = 0` for `steps` steps.
pub fn sigmas(steps: usize, shift: f64) -> Vec<f64> {
    (0..=steps)
        .map(|j| {
            let u = 1.0 - j as f64 / steps as f64;
            shift * u / (1.0 + (shift - 1.0) * u)
        })
        .collect()
}

/// The model timestep of a noise level: `t = 1000 sigma`.
pub fn timestep(sigma: f64) -> f64 {
    1000.0 * sigma
}

/// How the chunk is kept continuous with the previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtcMode {
    Inpaint,
    Guided,
}

impl RtcMode {
    pub fn parse(s: &str) -> Result<RtcMode> {
        match s {
            "inpaint" => Ok(RtcMode::Inpaint),
            "guided" => Ok(RtcMode::Guided),
            _ => Err(Error::arg("rtc", s, "expected `inpaint` or `guided`")),
        }
    }
}

/// Real-time chunking options of a call; the prefix `Y` and the delay `d`
/// are per-sample inputs (`rtc.prefix`, `rtc.delay`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rtc {
    pub mode: RtcMode,
    /// Execution horizon `s` (actions executed before the next chunk).
    pub horizon: usize,
    /// Guidance weight clip `beta` (guided only).
    pub beta: f64,
}

impl Rtc {
    /// Check the options against the chunk length `H`.
    pub fn validate(&self, chunk: usize) -> Result<()> {
        if self.horizon == 0 || self.horizon > chunk {
            return Err(Error::arg(
                "rtc",
                "--rtc-horizon",
                format!("{} is outside 1..={chunk} (the action chunk)", self.horizon),
            ));
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return Err(Error::arg(
                "rtc",
                "--rtc-beta",
                format!("{} must be finite and >= 0", self.beta),
            ));
        }
        Ok(())
    }
}

/// Guided-RTC soft mask `W_i`, `i < chunk`, for horizon `s` and delay `d`
/// (the same function the GPU path uploads, in f64).
pub use ewam_kernels::flow::rtc_soft_mask_f64 as rtc_prefix_weights;

/// Guidance weight `w(sigma) = min(beta, ((1-sigma)^2 + sigma^2) / ((1-sigma) sigma))`,
/// `beta` at sigma = 1 (and at sigma = 0, where the ratio diverges as well).
pub use ewam_kernels::flow::guidance_weight as rtc_guidance_weight;

/// One Euler step `x <- x + (sigma_next - sigma) v` (f64 arithmetic, f32 storage).
pub fn euler_step(x: &mut [f32], v: &[f32], sigma: f64, sigma_next: f64) {
    let dt = sigma_next - sigma;
    for (x, &v) in x.iter_mut().zip(v) {
        *x = (*x as f64 + dt * v as f64) as f32;
    }
}

/// Guided RTC on one sample's action velocity `v [chunk, action_dim]` at the
/// current chunk `x` and noise level `sigma`, with prefix `y` and mask `w_rows`
/// (from [`rtc_prefix_weights`]).
pub fn rtc_guide(
    v: &mut [f32],
    x: &[f32],
    y: &[f32],
    w_rows: &[f64],
    action_dim: usize,
    sigma: f64,
    beta: f64,
) {
    let g = rtc_guidance_weight(sigma, beta);
    for (i, &wi) in w_rows.iter().enumerate() {
        for k in i * action_dim..(i + 1) * action_dim {
            let x0_hat = x[k] as f64 - sigma * v[k] as f64;
            let e = wi * (y[k] as f64 - x0_hat);
            v[k] = (v[k] as f64 - g * e) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_runs_from_noise_to_data() {
        for shift in [1.0, 5.0] {
            let s = sigmas(5, shift);
            assert_eq!(s.len(), 6);
            assert_eq!(s[0], 1.0);
            assert_eq!(s[5], 0.0);
            assert!(s.windows(2).all(|w| w[1] < w[0]));
        }
        // shift 1 is linear; shift 5 at u = 0.5 gives 5/6
        assert!((sigmas(4, 1.0)[1] - 0.75).abs() < 1e-15);
        assert!((sigmas(2, 5.0)[1] - 2.5 / 3.0).abs() < 1e-15);
    }

    #[test]
    fn prefix_weights_follow_the_soft_mask() {
        // H = 16, s = 5, d = 4 (the tiny-rtc-guided fixture's first sample)
        let w = rtc_prefix_weights(16, 5, 4);
        assert_eq!(&w[..4], &[1.0; 4]);
        // i = d: c = (H-s-d)/(H-s-d+1) = 7/8
        let c: f64 = 7.0 / 8.0;
        assert!((w[4] - c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0)).abs() < 1e-15);
        assert!(w[4..11].windows(2).all(|p| p[1] < p[0] && p[1] > 0.0));
        assert_eq!(&w[11..], &[0.0; 5]);
        // delay 0: no hard prefix; horizon = chunk: nothing soft
        assert!(rtc_prefix_weights(16, 5, 0)[0] < 1.0);
        assert_eq!(
            rtc_prefix_weights(16, 16, 3),
            [[1.0; 3].as_slice(), &[0.0; 13]].concat()
        );
    }

    #[test]
    fn guidance_weight_is_clipped_by_beta() {
        assert_eq!(rtc_guidance_weight(1.0, 5.0), 5.0);
        assert_eq!(rtc_guidance_weight(0.0, 5.0), 5.0);
        // at sigma = 1/2 the ratio is 2
        assert!((rtc_guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-15);
        assert_eq!(rtc_guidance_weight(0.5, 1.5), 1.5);
        assert_eq!(rtc_guidance_weight(0.99, 5.0), 5.0);
    }

    #[test]
    fn guidance_subtracts_the_weighted_prefix_error() {
        // W = 1, w = 1: v <- v - (y - (x - sigma v)).
        let x = [0.5f32, -1.0];
        let y = [2.0f32, 3.0];
        let mut v = [0.25f32, 0.5];
        rtc_guide(&mut v, &x, &y, &[1.0], 2, 0.5, 1.0);
        // v' = v - (y - x + sigma v)
        assert_eq!(v, [0.25 - (2.0 - 0.5 + 0.125), 0.5 - (3.0 + 1.0 + 0.25)]);
    }

    #[test]
    fn rtc_options_are_checked() {
        let r = Rtc {
            mode: RtcMode::Guided,
            horizon: 5,
            beta: 5.0,
        };
        r.validate(16).unwrap();
        assert!(Rtc { horizon: 0, ..r }.validate(16).is_err());
        assert!(Rtc { horizon: 17, ..r }.validate(16).is_err());
        assert!(Rtc {
            beta: f64::NAN,
            ..r
        }
        .validate(16)
        .is_err());
        assert!(RtcMode::parse("blend").is_err());
    }
}
