//! The plain CPU reference of the attention kernels.

use super::launch::Inject;
use super::tiles::{QuerySeg, SourceId, MAX_SOURCES};
use crate::tolerance::Tolerance;

/// Tolerance against [`attention_cpu`]: the online softmax rescales partial
/// sums in a different order than the plain two-pass reference (f64), giving
/// errors of a few f32 ulps of the largest |v| (values here are O(1)).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-4, 2e-5);

/// Tolerance of the matrix-unit kernel ([`AttentionStrategy::Coop`]) against
/// [`attention_cpu`] run on Q, K and V rounded to f16 (what the matrix units
/// multiply; f16 x f16 products are exact in the f32 accumulators). What is
/// left is P rounded to f16 for P V, while the row sum `l` and the telemetry
/// use the f32 probabilities: each `p_j` gains a relative error of at most
/// `u = 2^-11` (round to nearest; below f16's normal range an absolute
/// `2^-25`, negligible), so `|sum_j (p~_j - p_j) v_j| / l <= u * max_j |v_j|`.
/// The tests' values lie in [-1, 1]: `atol = 2^-11` plus the f32 tolerance
/// of [`TOLERANCE`]. The bound scales with `max |v|` for other data
/// (docs/DECISIONS.md).
pub const COOP_TOLERANCE: Tolerance = Tolerance::new(1e-4, 4.883e-4 + 2e-5);

/// Plain reference: scores and softmax materialised per (query row, head)
/// over the visible keys, in f64. Applies the same hide mask and injection to
/// steered segments. `inputs` are f32 views of the input tensors (f16 already
/// decoded); `inject` reads input 4 at `base + step * step_stride + row * ld`.
/// Writes `out` and returns per-segment telemetry sums
/// `[segments][MAX_SOURCES]`.
#[allow(clippy::too_many_arguments)]
pub fn attention_cpu(
    inputs: [&[f32]; 5],
    segs: &[QuerySeg],
    heads: usize,
    head_dim: usize,
    hide_mask: u32,
    inject: Option<Inject>,
    step: usize,
    out: &mut [f32],
) -> Vec<[f64; MAX_SOURCES]> {
    let scale = 1.0 / (head_dim as f64).sqrt();
    let width = heads * head_dim;
    let mut tel = vec![[0.0f64; MAX_SOURCES]; segs.len()];
    for (si, q) in segs.iter().enumerate() {
        // Gather the visible keys: (input, k offset, v offset, source).
        let mut keys: Vec<(usize, usize, usize, Option<SourceId>)> = Vec::new();
        for k in &q.keys {
            if q.steered && k.source.is_some_and(|s| hide_mask & s.bit() != 0) {
                continue;
            }
            for j in 0..k.rows {
                match inject {
                    Some(inj)
                        if q.steered && k.source.is_some_and(|s| inj.sources & s.bit() != 0) =>
                    {
                        let b = inj.base + step * inj.step_stride + (k.inject_row0 + j) * inj.ld;
                        keys.push((4, b, b + width, k.source));
                    }
                    _ => keys.push((k.input, k.k_base + j * k.ld, k.v_base + j * k.ld, k.source)),
                }
            }
        }
        for r in 0..q.rows {
            let qrow = &inputs[q.input][q.q_base + r * q.q_ld..];
            for h in 0..heads {
                let qh = &qrow[h * head_dim..][..head_dim];
                let scores: Vec<f64> = keys
                    .iter()
                    .map(|&(s, kb, _, _)| {
                        let kh = &inputs[s][kb + h * head_dim..][..head_dim];
                        qh.iter()
                            .zip(kh)
                            .map(|(&a, &b)| a as f64 * b as f64)
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|s| (s - m).exp()).collect();
                let z: f64 = e.iter().sum();
                let o = &mut out[q.o_base + r * q.o_ld + h * head_dim..][..head_dim];
                for d in 0..head_dim {
                    let mut acc = 0.0f64;
                    for (ki, &(s, _, vb, _)) in keys.iter().enumerate() {
                        acc += e[ki] * inputs[s][vb + h * head_dim + d] as f64;
                    }
                    o[d] = if z > 0.0 { (acc / z) as f32 } else { 0.0 };
                }
                if q.telemetry && z > 0.0 {
                    for (ki, &(_, _, _, src)) in keys.iter().enumerate() {
                        if let Some(s) = src {
                            tel[si][s.index()] += e[ki] / z;
                        }
                    }
                }
            }
        }
    }
    tel
}
