//! The Qwen3-VL fixtures of `tests/fixtures/qwen3vl` (written by
//! `tools/qwen3vl_fixtures.py`): their directories, images and expected
//! tensors, and the rel-L2 comparison that reports its worst element.

use std::path::{Path, PathBuf};

use ewam::images::Rgb8;
use safetensors::{Dtype, SafeTensors};

/// `tests/fixtures/qwen3vl/CASE` (`CASE`: `a`, `b`; see its README).
pub fn fixture_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/qwen3vl")
        .join(case)
}

/// Every fixture directory under `tests/fixtures/qwen3vl` (those holding an
/// `expected.safetensors`), sorted; at least two.
pub fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen3vl");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("expected.safetensors").is_file())
        .collect();
    dirs.sort();
    assert!(
        dirs.len() >= 2,
        "expected at least two fixtures in {root:?}"
    );
    dirs
}

/// The images of a fixture: `image0.png`, `image1.png`, ...
pub fn images(dir: &Path) -> Vec<Rgb8> {
    (0..)
        .map(|i| dir.join(format!("image{i}.png")))
        .take_while(|p| p.is_file())
        .map(|p| Rgb8::from_file(&p).unwrap())
        .collect()
}

/// `(shape, values)` of the I32 tensor `name`.
pub fn i32s(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<i32>) {
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), Dtype::I32, "{name}");
    let v = t
        .data()
        .chunks_exact(4)
        .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (t.shape().to_vec(), v)
}

/// `(shape, values)` of the F32 tensor `name`.
pub fn f32s(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap();
    assert_eq!(t.dtype(), Dtype::F32, "{name}");
    let v = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (t.shape().to_vec(), v)
}

/// `(rel-L2, worst index, |error| there)` of `got` against `want`:
/// `sqrt(sum (g - w)^2 / sum w^2)` in f64; a NaN error is the worst.
pub fn rel_l2_worst(got: &[f32], want: &[f32]) -> (f64, usize, f64) {
    assert_eq!(got.len(), want.len());
    let (mut num, mut den, mut worst, mut wi) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let e = (g as f64 - w as f64).abs();
        num += e * e;
        den += (w as f64) * (w as f64);
        if e > worst || e.is_nan() {
            worst = e;
            wi = i;
        }
    }
    ((num / den.max(1e-300)).sqrt(), wi, worst)
}
