//! The parsers the fuzz targets drive (fuzz/, docs/DECISIONS.md "Fuzzing"),
//! on the stable toolchain and without a GPU:
//!
//! - the from-bytes entry points the targets call (`stfile::header_from_bytes`,
//!   `WeightFile::check_header`, `io::arrays_from_bytes`) give exactly what
//!   the file readers give, results and error messages alike;
//! - every committed seed (fuzz/corpus/TARGET) goes through its target's
//!   calls (fuzz/src/lib.rs, included here) without a panic, and reaches
//!   the checks it is there for;
//! - every input a fuzz run found crashing (tests/data/fuzz/TARGET,
//!   minimised) now gets a named error.

mod common;

#[path = "../fuzz/src/lib.rs"]
mod fuzz_logic;

use std::path::{Path, PathBuf};

use common::files::{fixture, scratch, CASES};
use ewam::files::arrays::{arrays_from_bytes, read_arrays};
use ewam::files::stfile::{header_from_bytes, read_header, Header};
use ewam::models::ewam::WeightFile;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The files of `dir`, sorted (none when it does not exist).
fn files_in(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.retain(|p| p.is_file());
    v.sort();
    v
}

/// A file and variants of it that hit each check of the header reader.
fn variants(bytes: &[u8]) -> Vec<(&'static str, Vec<u8>)> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut huge = bytes.to_vec();
    huge[..8].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    let mut not_json = bytes.to_vec();
    not_json[8] = b'x';
    let text =
        String::from_utf8_lossy(&bytes[8..8 + n]).replacen("\"shape\":[", "\"shape\":[3,", 1);
    let mut reshaped = (text.len() as u64).to_le_bytes().to_vec();
    reshaped.extend(text.as_bytes());
    reshaped.extend(&bytes[8 + n..]);
    vec![
        ("whole", bytes.to_vec()),
        ("7 bytes", bytes[..7].to_vec()),
        ("header only", bytes[..8 + n].to_vec()),
        ("one byte short", bytes[..bytes.len() - 1].to_vec()),
        ("header length huge", huge),
        ("header not JSON", not_json),
        ("a shape changed", reshaped),
    ]
}

fn outcome<T: std::fmt::Debug>(r: ewam::Result<T>) -> String {
    match r {
        Ok(v) => format!("ok {v:?}"),
        Err(e) => format!("error {e}"),
    }
}

fn header_key(h: Header) -> impl std::fmt::Debug {
    (h.path, h.metadata, h.entries, h.file_len)
}

#[test]
fn from_bytes_readers_match_the_file_readers() {
    let dir = scratch("from_bytes_readers");
    for case in CASES {
        for file in ["model", "inputs"] {
            let mut outcomes = std::collections::BTreeSet::new();
            let bytes = std::fs::read(fixture(case, file)).unwrap();
            for (what, v) in variants(&bytes) {
                let p = dir.join(format!("{case}-{file}.safetensors"));
                std::fs::write(&p, &v).unwrap();
                let from_file = outcome(read_header(&p).map(|(_, h)| header_key(h)));
                let from_bytes = header_from_bytes(&p, &v);
                let label = format!("{case}/{file}, {what}");
                let parsed = match &from_bytes {
                    Ok(h) => format!("ok {:?}", header_key(h.clone())),
                    Err(e) => format!("error {e}"),
                };
                assert_eq!(from_file, parsed, "{label}: header");
                outcomes.insert(from_file);
                if file == "model" {
                    let opened =
                        WeightFile::open(&p).map(|w| (w.config().clone(), w.tensors().to_vec()));
                    let checked = from_bytes.and_then(|h| WeightFile::check_header(&p, &h));
                    assert_eq!(outcome(opened), outcome(checked), "{label}: weights");
                } else {
                    let read = outcome(read_arrays(&p));
                    assert_eq!(read, outcome(arrays_from_bytes(&p, &v)), "{label}: arrays");
                }
            }
            // The variants reach distinct checks (success and six different
            // errors), so the comparisons are not between identical failures.
            assert_eq!(outcomes.len(), 7, "{case}/{file}: {outcomes:#?}");
            assert!(
                outcomes.iter().any(|o| o.starts_with("ok")),
                "{case}/{file}"
            );
        }
    }
}

fn corpus(target: &str) -> Vec<PathBuf> {
    let files = files_in(&root().join("fuzz/corpus").join(target));
    assert!(!files.is_empty(), "no seeds in fuzz/corpus/{target}");
    files
}

#[test]
fn weights_header_seeds_reach_the_schema_check() {
    for p in corpus("weights_header") {
        let data = std::fs::read(&p).unwrap();
        let r = fuzz_logic::weights_header(&data);
        // Header-only seeds, padded, are whole valid weights files.
        let cfg = r.unwrap_or_else(|| panic!("{}: no header parsed", p.display()));
        cfg.unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    }
}

#[test]
fn inputs_file_seeds_resolve() {
    for p in corpus("inputs_file") {
        let data = std::fs::read(&p).unwrap();
        let r = fuzz_logic::inputs_file(&data)
            .unwrap_or_else(|| panic!("{}: not read as arrays", p.display()));
        // Each fixture resolves for exactly the config it was made for.
        assert_eq!(
            r.iter().filter(|r| r.is_ok()).count(),
            1,
            "{}: {r:?}",
            p.display()
        );
    }
}

#[test]
fn observation_seeds_parse() {
    for p in corpus("observation") {
        let data = std::fs::read(&p).unwrap();
        let r = fuzz_logic::observation(&data);
        assert!(r.iter().any(|e| e.is_none()), "{}: {r:?}", p.display());
    }
}

/// A msgpack-numpy array with the given dtype string.
fn ndarray(dtype: &str, shape: &[u64], data: Vec<u8>) -> rmpv::Value {
    use rmpv::Value;
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
        ),
    ])
}

/// A dtype string whose third byte falls inside a multi-byte character
/// (`<é4`: `<`, then `é` as the two bytes 0xC3 0xA9) used to panic in
/// `Dtype::parse` ("byte index 2 is not a char boundary") and take the
/// server's connection task down with it; now it is a named field error,
/// as is every other non-ASCII dtype.
#[test]
fn a_non_ascii_dtype_is_a_named_field_error() {
    use ewam::serve::wire::{decode_observation, encode, map, Dtype};
    for bad in ["<é4", "<fé", "é<f4", "<f\u{663}"] {
        assert!(Dtype::parse(bad).is_none(), "{bad}");
        let msg = encode(&map(vec![("vl/hidden", ndarray(bad, &[1], vec![0; 4]))]));
        let e = decode_observation(&msg, ewam::serve::observation::KEYS.len()).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("vl/hidden"), "{e}");
        assert!(e.message.contains("not a NumPy numeric dtype"), "{e}");
        let replies = fuzz_logic::observation(&msg);
        assert!(
            replies
                .iter()
                .all(|r| r.as_deref().is_some_and(|m| m.contains("vl/hidden"))),
            "{replies:?}"
        );
    }
}

/// The seeds of the front end's targets go through their calls without a
/// panic and reach what they are there for: the images decode (the cut
/// JPEG is refused as truncated), the configs parse as their kind and pass
/// the cross-checks where they belong together, the tuner caches parse.
#[test]
fn front_end_and_tuner_seeds_reach_their_checks() {
    for p in corpus("image_file") {
        let r = fuzz_logic::image_file(&std::fs::read(&p).unwrap());
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        match name.starts_with("cut") {
            true => assert!(
                r.as_ref().is_err_and(|e| e.contains("truncated")),
                "{name}: {r:?}"
            ),
            false => assert!(r.is_ok(), "{name}: {r:?}"),
        }
    }
    let mut kinds = [0usize; 3];
    for p in corpus("front_configs") {
        let out = fuzz_logic::front_configs(&std::fs::read(&p).unwrap());
        for (k, e) in out.iter().take(3).enumerate() {
            kinds[k] += usize::from(e.is_none());
        }
        if let Some(schema) = out.get(3) {
            // An accepted Qwen3-VL config reaches its schema: against an
            // empty checkpoint, every tensor is missing.
            let e = schema.as_deref().unwrap_or_default();
            assert!(e.contains("missing (expected shape"), "{p:?}: {e}");
        }
    }
    assert!(
        kinds.iter().all(|&n| n >= 1),
        "each config kind parses from a seed: {kinds:?}"
    );
    for p in corpus("tune_cache") {
        let r = fuzz_logic::tune_cache(&std::fs::read(&p).unwrap());
        assert!(r.is_none(), "{p:?}: {r:?}");
    }
    let bad = fuzz_logic::tune_cache(&[0xff, 0xfe]).unwrap();
    assert!(
        bad.contains("tuner cache") && bad.contains("UTF-8"),
        "{bad}"
    );
}
