//! SplitMix64 and the SPEC section 6 normal generator.
//!
//! `next_u64`: state += 0x9E3779B97F4A7C15, then the standard mix.
//! Uniform in (0, 1]: `((x >> 11) + 1) * 2^-53`.
//! Normals: Box-Muller in f64 on consecutive draws (u1, u2), yielding both
//! `r cos(theta)` and then `r sin(theta)`, each rounded to f32; an odd count
//! drops the last sine. The same generator seeds the tests' random data.

#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
    spare: Option<f64>,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 {
            state: seed,
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1] with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// One standard normal (f64) from the Box-Muller stream.
    pub fn normal_f64(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let theta = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * theta.sin());
        r * theta.cos()
    }

    /// `n` standard normals rounded to f32, continuing the stream.
    pub fn normals(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.normal_f64() as f32).collect()
    }

    /// Uniform f32 in [lo, hi) (test data).
    pub fn uniform_f32(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n)
            .map(|_| lo + (hi - lo) * (1.0 - self.uniform()) as f32)
            .collect()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Guards the generator against drift: the published SplitMix64 vector.
    #[test]
    fn splitmix64_reference_vector() {
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xe220a8397b1dcdaf);
        assert_eq!(r.next_u64(), 0x6e789e6aa1b965f4);
    }

    #[test]
    fn uniform_is_in_half_open_unit_interval() {
        let mut r = SplitMix64::new(7);
        for _ in 0..10000 {
            let u = r.uniform();
            assert!(u > 0.0 && u <= 1.0, "{u}");
        }
    }

    #[test]
    fn normals_have_unit_moments() {
        let mut r = SplitMix64::new(3);
        let v = r.normals(200_000);
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "var {var}");
    }
}
