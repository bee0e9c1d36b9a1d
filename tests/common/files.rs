//! Files of the tests: the reference fixtures, scratch directories, and
//! safetensors header surgery for the loader's error tests.

use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

/// The reference cases of tests/fixtures (see its README), with the
/// RTC flags each was computed with.
pub const CASES: &[&str] = &[
    "tiny-isolated",
    "tiny-full",
    "tiny-cross",
    "tiny-rtc-inpaint",
    "tiny-rtc-guided",
    "tiny-queries",
    "tiny-bidirectional",
    "tiny-subtask",
];

/// `tests/fixtures/CASE/FILE.safetensors` (`FILE`: `model`, `inputs`,
/// `expected`).
pub fn fixture(case: &str, file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(case)
        .join(format!("{file}.safetensors"))
}

/// The weights of the `tiny-isolated` fixture, the serve tests' model.
pub fn tiny_weights() -> PathBuf {
    fixture("tiny-isolated", "model")
}

/// A fresh scratch directory for one test.
pub fn scratch(test: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Split a safetensors file into (header object, data bytes).
pub fn split(bytes: &[u8]) -> (Map<String, Value>, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header.as_object().unwrap().clone(), bytes[8 + n..].to_vec())
}

/// Join a header object and data bytes into a safetensors file.
pub fn join(header: &Map<String, Value>, data: &[u8]) -> Vec<u8> {
    let mut h = serde_json::to_vec(&Value::Object(header.clone())).unwrap();
    h.resize(h.len().div_ceil(8) * 8, b' ');
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend(data);
    out
}

/// Copy fixture `case/file` to `dir/name` after editing its header and data.
pub fn edited(
    case: &str,
    file: &str,
    dir: &Path,
    name: &str,
    edit: impl FnOnce(&mut Map<String, Value>, &mut Vec<u8>),
) -> PathBuf {
    let bytes = std::fs::read(fixture(case, file)).unwrap();
    let (mut header, mut data) = split(&bytes);
    edit(&mut header, &mut data);
    let p = dir.join(name);
    std::fs::write(&p, join(&header, &data)).unwrap();
    p
}
