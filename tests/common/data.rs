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
