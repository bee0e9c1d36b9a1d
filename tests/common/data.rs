//! Seeded data and error assertions of the kernel tests.

use ewam::kernels::rng::SplitMix64;

/// Seeded uniform data in [-1, 1).
pub fn rand(rng: &mut SplitMix64, n: usize) -> Vec<f32> {
    rng.uniform_f32(n, -1.0, 1.0)
}

/// Assert that `r` is an error whose message mentions every needle (the
/// kernel, the argument, the limit...).
pub fn expect_err<T>(r: Result<T, ewam::Error>, needle: &[&str]) {
    match r {
        Ok(_) => panic!("expected an error mentioning {needle:?}"),
        Err(e) => {
            let s = e.to_string();
            for n in needle {
                assert!(s.contains(n), "error {s:?} should mention {n:?}");
            }
        }
    }
}

/// `(index, |got - want|)` of the largest absolute difference (the first
/// one on ties; `(0, 0.0)` when empty).
pub fn max_abs_worst(got: &[f32], want: &[f32]) -> (usize, f32) {
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .enumerate()
        .fold((0, 0.0f32), |m, (i, e)| if e > m.1 { (i, e) } else { m })
}
