//! NaN-aware comparison of a kernel's output against its CPU reference.
//!
//! `|x - y| <= max(rtol * |y|, atol)` element by element, where `y` is the
//! reference. A NaN or infinity on either side that is not matched exactly on
//! the other fails. The report names the worst element, its absolute and
//! relative error, and the relative L2 error of the whole tensor.

/// A per-kernel tolerance. Each kernel states its own with a comment saying why.
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    pub rtol: f32,
    pub atol: f32,
}

/// Outcome of a comparison.
#[derive(Debug, Clone)]
pub struct Report {
    pub ok: bool,
    pub worst_index: usize,
    pub worst_abs: f32,
    pub worst_rel: f32,
    pub got: f32,
    pub want: f32,
    pub rel_l2: f64,
    pub len: usize,
    pub failures: usize,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} elements out of tolerance; worst at index {}: got {} want {} (abs {:.3e}, rel {:.3e}); rel L2 {:.3e}",
            self.failures, self.len, self.worst_index, self.got, self.want, self.worst_abs, self.worst_rel, self.rel_l2
        )
    }
}

impl Tolerance {
    pub const fn new(rtol: f32, atol: f32) -> Self {
        Tolerance { rtol, atol }
    }

    /// Compare `got` against the reference `want`.
    pub fn compare(&self, got: &[f32], want: &[f32]) -> Report {
        let mut r = Report {
            ok: got.len() == want.len(),
            worst_index: 0,
            worst_abs: 0.0,
            worst_rel: 0.0,
            got: f32::NAN,
            want: f32::NAN,
            rel_l2: 0.0,
            len: want.len(),
            failures: if got.len() == want.len() {
                0
            } else {
                want.len().max(got.len())
            },
        };
        let mut worst_score = -1.0f64;
        let (mut num, mut den) = (0.0f64, 0.0f64);
        for (i, (&x, &y)) in got.iter().zip(want).enumerate() {
            let same_special = (x.is_nan() && y.is_nan()) || (x.is_infinite() && x == y);
            let abs = (x - y).abs();
            let rel = abs / y.abs().max(f32::MIN_POSITIVE);
            let bound = (self.rtol * y.abs()).max(self.atol);
            let pass = same_special || abs <= bound;
            // Score by how far past the bound an element is; non-finite worst.
            let score = if same_special {
                0.0
            } else if !abs.is_finite() {
                f64::INFINITY
            } else {
                abs as f64 / bound.max(f32::MIN_POSITIVE) as f64
            };
            if score > worst_score {
                worst_score = score;
                r.worst_index = i;
                r.worst_abs = abs;
                r.worst_rel = rel;
                r.got = x;
                r.want = y;
            }
            if !pass {
                r.failures += 1;
                r.ok = false;
            }
            if x.is_finite() && y.is_finite() {
                num += ((x - y) as f64).powi(2);
                den += (y as f64).powi(2);
            }
        }
        r.rel_l2 = if den > 0.0 {
            (num / den).sqrt()
        } else {
            num.sqrt()
        };
        r
    }
}

/// Relative L2 error `||got - want|| / ||want||` (f64 accumulation).
pub fn rel_l2(got: &[f32], want: &[f32]) -> f64 {
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for (&x, &y) in got.iter().zip(want) {
        num += ((x - y) as f64).powi(2);
        den += (y as f64).powi(2);
    }
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    if den > 0.0 {
        (num / den).sqrt()
    } else {
        num.sqrt()
    }
}
