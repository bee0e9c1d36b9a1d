//! CPU math the models' references share: an f64 dot product in a fixed
//! order and the LayerNorm and RMSNorm every reference is built from; and
//! the finiteness check of a front end's outputs.

use crate::{Error, Result};

/// `values` (the output `name` of `what`) all finite, else an
/// [`Error::NonFinite`] naming the output, how many values and the first
/// index: a front end's outputs are checked like the policy's.
pub fn check_finite(what: &str, name: &str, values: &[f32]) -> Result<()> {
    let bad = values.iter().filter(|v| !v.is_finite()).count();
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(first) => Err(Error::NonFinite {
            outputs: vec![name.to_string()],
            samples: vec![0],
            message: format!(
                "{what}: `{name}` holds {bad} NaN or infinite values of {} (the first at index \
                 {first}); check the weights (`ewam check-weights`) and the inputs",
                values.len()
            ),
        }),
    }
}

/// `sum a_i b_i` in f64 (four partial sums, a fixed order).
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    let mut s = [0f64; 4];
    let n4 = a.len() / 4 * 4;
    for i in (0..n4).step_by(4) {
        for k in 0..4 {
            s[k] += a[i + k] as f64 * b[i + k] as f64;
        }
    }
    let mut tail = 0f64;
    for i in n4..a.len() {
        tail += a[i] as f64 * b[i] as f64;
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// LayerNorm over rows of `dim`: `(x - mean) / sqrt(var + eps)` (biased
/// variance), then `* weight + bias` when given.
pub fn layernorm(
    x: &[f32],
    dim: usize,
    eps: f64,
    weight: Option<&[f32]>,
    bias: Option<&[f32]>,
) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (xr, yr) in x.chunks_exact(dim).zip(y.chunks_exact_mut(dim)) {
        let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
        let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..dim {
            let mut v = (xr[i] as f64 - mean) * inv;
            if let Some(w) = weight {
                v *= w[i] as f64;
            }
            if let Some(b) = bias {
                v += b[i] as f64;
            }
            yr[i] = v as f32;
        }
    }
    y
}

/// `RMS(x, w) = x / sqrt(mean(x^2) + eps) * w` over rows of `w.len()`.
pub fn rmsnorm(x: &[f32], w: &[f32], eps: f64) -> Vec<f32> {
    let dim = w.len();
    let mut y = vec![0f32; x.len()];
    for (xr, yr) in x.chunks_exact(dim).zip(y.chunks_exact_mut(dim)) {
        let ms = dot(xr, xr) / dim as f64;
        let inv = 1.0 / (ms + eps).sqrt();
        for i in 0..dim {
            yr[i] = (xr[i] as f64 * inv * w[i] as f64) as f32;
        }
    }
    y
}
