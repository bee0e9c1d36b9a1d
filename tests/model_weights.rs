//! The weights loader's checks, one regression test per failure it must name,
//! and the init-weights writer (deterministic, loadable, atomic).

mod common;

use ewam::kernels::Dtype;
use ewam::models::ewam::{init_weights, schema, Config, WeightFile, Weights};
use ewam::Error;
use serde_json::{json, Value};

use common::files::{edited, fixture, scratch};

fn open_err(p: &std::path::Path) -> Error {
    let e = WeightFile::open(p).unwrap_err();
    println!("{e}");
    e
}

#[test]
fn fixture_files_load_and_match_the_schema() {
    let f = WeightFile::open(fixture("tiny-isolated", "model")).unwrap();
    assert_eq!(f.tensors().len(), 140);
    assert_eq!(f.config(), &Config::tiny());
    let f = WeightFile::open(fixture("tiny-cross", "model")).unwrap();
    assert_eq!(f.tensors().len(), 180);
    let t = f.info("video.blocks.2.cross_attn.o.weight").unwrap();
    assert_eq!((t.shape.clone(), t.dtype), (vec![64, 64], Dtype::F32));
    assert_eq!(f.read_f32("action.registers").unwrap().len(), 2 * 48);
    assert!(f.read_bytes("video.no_such.weight").is_err());
}

/// Guards against silently reading past the end of a cut-off download.
#[test]
fn truncated_file_is_an_error_naming_the_file() {
    let dir = scratch("truncated");
    let bytes = std::fs::read(fixture("tiny-isolated", "model")).unwrap();
    let p = dir.join("cut.safetensors");
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    match open_err(&p) {
        Error::File { path, message } => {
            assert_eq!(path, p);
            assert!(message.contains("truncated"), "{message}");
        }
        e => panic!("{e}"),
    }
    // cut inside the header
    std::fs::write(&p, &bytes[..5000]).unwrap();
    assert!(matches!(open_err(&p), Error::File { path, .. } if path == p));
}

#[test]
fn not_safetensors_bytes_are_an_error_naming_the_file() {
    let dir = scratch("not_st");
    let p = dir.join("notes.safetensors");
    std::fs::write(&p, b"these are not the weights you are looking for").unwrap();
    assert!(
        matches!(open_err(&p), Error::File { path, message } if path == p && message.contains("not a safetensors"))
    );
    // a plausible length followed by garbage
    let mut b = 16u64.to_le_bytes().to_vec();
    b.extend(b"{not json at all");
    std::fs::write(&p, &b).unwrap();
    assert!(matches!(open_err(&p), Error::File { message, .. } if message.contains("not JSON")));
    std::fs::write(&p, b"abc").unwrap();
    assert!(matches!(open_err(&p), Error::File { .. }));
}

#[test]
fn missing_config_metadata_is_an_error() {
    let dir = scratch("no_config");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        h.remove("__metadata__");
    });
    assert!(matches!(open_err(&p), Error::File { message, .. } if message.contains("ewam.config")));
}

#[test]
fn invalid_config_metadata_names_the_field() {
    let dir = scratch("bad_config");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        let text = h["__metadata__"]["ewam.config"].as_str().unwrap();
        let mut c: Value = serde_json::from_str(text).unwrap();
        c["video"]["latent_height"] = json!(5);
        h["__metadata__"]["ewam.config"] = Value::String(c.to_string());
    });
    assert!(matches!(open_err(&p), Error::Config { field, .. } if field == "video.latent_height"));
}

#[test]
fn missing_tensor_is_named() {
    let dir = scratch("missing_tensor");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        h.remove("action.blocks.1.ffn.2.bias");
    });
    match open_err(&p) {
        Error::Tensor { name, message, .. } => {
            assert_eq!(name, "action.blocks.1.ffn.2.bias");
            assert!(message.contains("missing"));
        }
        e => panic!("{e}"),
    }
}

#[test]
fn extra_tensor_is_named() {
    let dir = scratch("extra_tensor");
    let p = edited(
        "tiny-isolated",
        "model",
        &dir,
        "m.safetensors",
        |h, data| {
            let n = data.len() as u64;
            data.extend([0u8; 16]);
            h.insert(
                "video.blocks.0.self_attn.rope_freqs".into(),
                json!({"dtype": "F32", "shape": [4], "data_offsets": [n, n + 16]}),
            );
        },
    );
    match open_err(&p) {
        Error::Tensor { name, message, .. } => {
            assert_eq!(name, "video.blocks.0.self_attn.rope_freqs");
            assert!(message.contains("extra"));
        }
        e => panic!("{e}"),
    }
}

#[test]
fn misshapen_tensor_is_named() {
    let dir = scratch("misshapen");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        // transposed: same bytes, wrong layout
        h["action.action_embedding.weight"]["shape"] = json!([16, 48]);
    });
    match open_err(&p) {
        Error::Tensor { name, message, .. } => {
            assert_eq!(name, "action.action_embedding.weight");
            assert!(
                message.contains("[16, 48]") && message.contains("[48, 16]"),
                "{message}"
            );
        }
        e => panic!("{e}"),
    }
}

#[test]
fn wrong_dtype_is_named() {
    let dir = scratch("wrong_dtype");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        h["vl.blocks.0.norm.weight"]["dtype"] = json!("I32");
    });
    match open_err(&p) {
        Error::Tensor { name, message, .. } => {
            assert_eq!(name, "vl.blocks.0.norm.weight");
            assert!(message.contains("I32"), "{message}");
        }
        e => panic!("{e}"),
    }
}

/// Guards "every problem in one error": a user fixing a converted
/// checkpoint sees the whole list at once.
#[test]
fn every_problem_is_reported_at_once() {
    let dir = scratch("all_problems");
    let p = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        h.remove("video.head.head.bias");
        h["vl.blocks.2.norm.weight"]["dtype"] = json!("I32");
        let e = h.remove("action.registers").unwrap();
        h.insert("action.register_tokens".into(), e);
    });
    match open_err(&p) {
        Error::File { message, .. } => {
            for name in [
                "video.head.head.bias",
                "vl.blocks.2.norm.weight",
                "action.registers",
                "action.register_tokens",
            ] {
                assert!(message.contains(name), "{name} not in {message}");
            }
        }
        e => panic!("{e}"),
    }
}

/// Guards reproducibility: the same preset and seed give the same bytes.
#[test]
fn init_weights_is_deterministic_and_loads_back() {
    let dir = scratch("init_weights");
    let cfg = Config::tiny();
    let (a, b, c) = (
        dir.join("a.safetensors"),
        dir.join("b.safetensors"),
        dir.join("c.safetensors"),
    );
    init_weights(&cfg, 7, Dtype::F32, &a, false).unwrap();
    init_weights(&cfg, 7, Dtype::F32, &b, false).unwrap();
    init_weights(&cfg, 8, Dtype::F32, &c, false).unwrap();
    let (ba, bb, bc) = (
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        std::fs::read(&c).unwrap(),
    );
    assert_eq!(ba, bb);
    assert_ne!(ba, bc);
    // no temporary files left behind
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 3);

    let loaded = Weights::load(&a).unwrap();
    assert_eq!(loaded.config, cfg);
    let mem = Weights::random(&cfg, 7, Dtype::F32).unwrap();
    for s in schema(&cfg) {
        assert_eq!(
            loaded.get(&s.name).unwrap(),
            mem.get(&s.name).unwrap(),
            "{}",
            s.name
        );
    }

    // The safetensors crate reads our files too.
    let st = safetensors::SafeTensors::deserialize(&ba).unwrap();
    assert_eq!(st.len(), 140);

    for dt in [Dtype::F16, Dtype::BF16] {
        let p = dir.join(format!("{dt}.safetensors"));
        init_weights(&cfg, 7, dt, &p, false).unwrap();
        let f = WeightFile::open(&p).unwrap();
        assert!(f.tensors().iter().all(|t| t.dtype == dt));
        let w = Weights::from_file(&f).unwrap();
        let mem = Weights::random(&cfg, 7, dt).unwrap();
        let name = "video.blocks.1.ffn.0.weight";
        assert_eq!(w.get(name).unwrap(), mem.get(name).unwrap());
        // odd element counts (phase_head.2.bias has 1) survive the half packing
        assert_eq!(w.get("action.phase_head.2.bias").unwrap().len(), 1);
    }
}

#[test]
fn init_weights_values_follow_the_documented_scales() {
    let cfg = Config::tiny();
    let w = Weights::random(&cfg, 3, Dtype::F32).unwrap();
    let max = |n: &str| w.get(n).unwrap().iter().fold(0f32, |m, &x| m.max(x.abs()));
    let bound = |fan_in: f32| (3.0 / fan_in).sqrt();
    assert!(max("video.blocks.0.ffn.0.weight") <= bound(64.0));
    assert!(max("video.blocks.0.ffn.0.weight") > 0.9 * bound(64.0));
    assert!(max("video.patch_embedding.weight") <= bound(16.0)); // fan_in C*pt*ph*pw
    assert!(max("video.blocks.0.modulation") <= 0.1);
    assert!(max("action.blocks.0.ffn.0.bias") <= 0.02);
    let norm = w.get("vl.blocks.0.self_attn.norm_q.weight").unwrap();
    assert!(norm.iter().all(|&x| (0.9..=1.1).contains(&x)));
    // per-tensor streams: the same tensor of two layers differs
    assert_ne!(
        w.get("video.blocks.0.ffn.0.weight").unwrap(),
        w.get("video.blocks.1.ffn.0.weight").unwrap()
    );
}

#[test]
fn init_weights_failure_leaves_nothing() {
    let dir = scratch("init_fail");
    let p = dir.join("missing-dir").join("w.safetensors");
    assert!(init_weights(&Config::tiny(), 1, Dtype::F32, &p, false).is_err());
    assert!(!p.exists());
    let mut bad = Config::tiny();
    bad.vl.layer_map = vec![0];
    let p = dir.join("w.safetensors");
    assert!(matches!(
        init_weights(&bad, 1, Dtype::F32, &p, false),
        Err(Error::Config { .. })
    ));
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
}
