//! The Qwen3-VL CPU reference against transformers (tests/fixtures/qwen3vl,
//! README there): 3D positions exactly, vision features, DeepStack features,
//! the decoder input and every hidden state within rel-L2 1e-4; the
//! checkpoint loader's strict schema (missing, misshapen, wrongly typed,
//! extra tensors and a wrong shard index are errors naming the tensor); the
//! config parser's transformers conventions and field-naming errors. No GPU.

mod common;

use std::path::PathBuf;

use ewam::files::arrays::{read_arrays, Array, ArrayData, Arrays};
use ewam::kernels::tolerance::rel_l2;
use ewam::models::qwen3vl::config::Qwen3VlConfig;
use ewam::models::qwen3vl::positions::{self, Grid};
use ewam::models::qwen3vl::reference::{self, erf};
use ewam::models::qwen3vl::weights::{load_host, schema, Checkpoint};
use serde_json::{json, Value};

use common::expect_err;
use common::files::{join, scratch, split};
use common::qwen3vl::fixture_dir;

/// The fixture checkpoints (tests/fixtures/qwen3vl/README.md).
const CASES: &[&str] = &["a", "b"];

/// The SPEC tolerance of the f32 path against transformers.
const TOL: f64 = 1e-4;

fn i32s(a: &Arrays, name: &str) -> (Vec<usize>, Vec<i32>) {
    let x = &a[name];
    match &x.data {
        ArrayData::I32(v) => (x.shape.clone(), v.clone()),
        other => panic!("`{name}` is {}, expected I32", other.dtype()),
    }
}

fn f32s<'a>(a: &'a Arrays, name: &str) -> &'a Array {
    let x = &a[name];
    assert!(x.as_f32().is_some(), "`{name}` is not F32");
    x
}

/// Compare and print; returns the error.
fn check(case: &str, what: &str, got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "{case}: length of {what}");
    let e = rel_l2(got, want);
    println!("{case}  {what:22} rel L2 {e:.2e}");
    assert!(e < TOL, "{case}: {what} rel L2 {e:.3e} over {TOL:e}");
    e
}

fn run_case(case: &str) {
    let dir = fixture_dir(case);
    let ck = Checkpoint::open(&dir).unwrap_or_else(|e| panic!("{case}: {e}"));
    let cfg = ck.config().clone();
    let w = load_host(&ck).unwrap();
    let want = read_arrays(&dir.join("expected.safetensors")).unwrap();

    let (_, tokens) = i32s(&want, "vl.tokens");
    let ids: Vec<u32> = tokens.iter().map(|&t| t as u32).collect();
    let (gshape, g) = i32s(&want, "image_grid_thw");
    let grids: Vec<Grid> = (0..gshape[0])
        .map(|i| {
            [
                g[3 * i] as usize,
                g[3 * i + 1] as usize,
                g[3 * i + 2] as usize,
            ]
        })
        .collect();
    let pixels = f32s(&want, "pixel_values").as_f32().unwrap();
    let out = reference::forward(&w, &cfg, &ids, pixels, &grids).unwrap();

    // Positions: exactly get_rope_index.
    let n = ids.len();
    let (pshape, p) = i32s(&want, "position_ids");
    assert_eq!(pshape, vec![3, n], "{case}: position_ids shape");
    for (i, pos) in out.positions.iter().enumerate() {
        for a in 0..3 {
            assert_eq!(
                pos[a],
                p[a * n + i] as i64,
                "{case}: position axis {a} of token {i}"
            );
        }
    }
    // The image mask is where the features went.
    let mask: Vec<u8> = match &want["vl.image_mask"].data {
        ArrayData::U8(v) => v.clone(),
        _ => panic!("vl.image_mask is not U8"),
    };
    let at = positions::image_token_positions(&ids, cfg.image_token_id);
    let from_mask: Vec<usize> = (0..n).filter(|&i| mask[i] == 1).collect();
    assert_eq!(at, from_mask, "{case}: image token positions");

    let vis = out.vision.as_ref().expect("the fixtures have images");
    check(
        case,
        "vision.embeds",
        &vis.embeds,
        f32s(&want, "vision.embeds").as_f32().unwrap(),
    );
    let ds = f32s(&want, "vision.deepstack");
    assert_eq!(
        ds.shape[0],
        vis.deepstack.len(),
        "{case}: DeepStack features"
    );
    let flat: Vec<f32> = vis.deepstack.concat();
    let per = flat.len() / vis.deepstack.len();
    for k in 0..vis.deepstack.len() {
        let w_k = &ds.as_f32().unwrap()[k * per..(k + 1) * per];
        check(
            case,
            &format!("vision.deepstack[{k}]"),
            &vis.deepstack[k],
            w_k,
        );
    }
    check(
        case,
        "embeds",
        &out.embeds,
        f32s(&want, "embeds").as_f32().unwrap(),
    );
    let hid = f32s(&want, "vl.hidden");
    let layers = cfg.text.num_hidden_layers;
    assert_eq!(
        hid.shape,
        vec![1, layers, n, cfg.text.hidden_size],
        "{case}: vl.hidden shape"
    );
    let per = n * cfg.text.hidden_size;
    for l in 0..layers {
        let w_l = &hid.as_f32().unwrap()[l * per..(l + 1) * per];
        check(case, &format!("vl.hidden[{l}]"), &out.hidden[l], w_l);
    }
}

#[test]
fn reference_matches_transformers_on_every_fixture() {
    for case in CASES {
        run_case(case);
    }
}

/// Fixture `a` (a single `model.safetensors`) copied to a scratch directory
/// with its header and data edited.
fn edited_a(
    test: &str,
    edit: impl FnOnce(&mut serde_json::Map<String, Value>, &mut Vec<u8>),
) -> PathBuf {
    let src = fixture_dir("a");
    let dir = scratch(test);
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
    let (mut header, mut data) = split(&bytes);
    edit(&mut header, &mut data);
    std::fs::write(dir.join("model.safetensors"), join(&header, &data)).unwrap();
    dir
}

#[test]
fn strict_schema_names_missing_misshapen_mistyped_and_extra_tensors() {
    let name = "model.language_model.layers.1.self_attn.q_norm.weight";
    let dir = edited_a("qwen3vl-missing", |h, _| {
        h.remove(name);
    });
    expect_err(Checkpoint::open(&dir), &[name, "missing", "[16]"]);

    let dir = edited_a("qwen3vl-shape", |h, _| {
        h[name]["shape"] = json!([4, 4]);
    });
    expect_err(
        Checkpoint::open(&dir),
        &[name, "shape [4, 4], expected [16]"],
    );

    let dir = edited_a("qwen3vl-dtype", |h, _| {
        h[name]["dtype"] = json!("I32");
    });
    expect_err(Checkpoint::open(&dir), &[name, "I32", "not a weight dtype"]);

    let extra = "model.visual.blocks.0.attn.extra";
    let dir = edited_a("qwen3vl-extra", |h, data| {
        let at = data.len();
        data.extend_from_slice(&[0u8; 16]);
        h.insert(
            extra.into(),
            json!({"dtype": "F32", "shape": [4], "data_offsets": [at, at + 16]}),
        );
    });
    expect_err(Checkpoint::open(&dir), &[extra, "extra"]);

    // Two problems: one error listing both.
    let dir = edited_a("qwen3vl-two", |h, _| {
        h.remove(name);
        h.remove("model.visual.pos_embed.weight");
    });
    expect_err(
        Checkpoint::open(&dir),
        &["2 tensors", name, "model.visual.pos_embed.weight"],
    );

    // An untied head is allowed and never read.
    let dir = edited_a("qwen3vl-lm-head", |h, data| {
        let at = data.len();
        data.extend_from_slice(&vec![0u8; 512 * 64 * 4]);
        h.insert(
            "lm_head.weight".into(),
            json!({"dtype": "F32", "shape": [512, 64], "data_offsets": [at, at + 512 * 64 * 4]}),
        );
    });
    let ck = Checkpoint::open(&dir).unwrap();
    assert!(ck.info("lm_head.weight").is_err());
    assert_eq!(ck.tensors().len(), schema(ck.config()).len());

    // A config whose schema differs from the checkpoint's tensors.
    let mut other = ck.config().clone();
    other.text.intermediate_size = 128;
    expect_err(
        ck.check_schema(&other),
        &["gate_proj.weight", "expected [128, 64]"],
    );
}

#[test]
fn sharded_checkpoint_and_its_index_are_checked() {
    let src = fixture_dir("b");
    let ck = Checkpoint::open(&src).unwrap();
    assert_eq!(ck.shards().len(), 4, "fixture b has four shards");
    // bf16 and f16 widen exactly: every stored value reads back.
    let t = ck.info("model.visual.pos_embed.weight").unwrap();
    assert_eq!(ck.read_f32(&t.name).unwrap().len(), t.numel());

    let dir = scratch("qwen3vl-index");
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
    }
    let index_path = dir.join("model.safetensors.index.json");
    let mut index: Value = serde_json::from_slice(&std::fs::read(&index_path).unwrap()).unwrap();
    let name = "model.language_model.norm.weight";
    let holder = index["weight_map"][name].as_str().unwrap().to_string();
    let wrong = if holder.contains("00001") {
        "model-00002-of-00004.safetensors"
    } else {
        "model-00001-of-00004.safetensors"
    };
    index["weight_map"][name] = json!(wrong);
    std::fs::write(&index_path, serde_json::to_vec(&index).unwrap()).unwrap();
    expect_err(
        Checkpoint::open(&dir),
        &[name, "shard index maps it to", wrong],
    );

    index["weight_map"][name] = json!("../elsewhere.safetensors");
    std::fs::write(&index_path, serde_json::to_vec(&index).unwrap()).unwrap();
    expect_err(
        Checkpoint::open(&dir),
        &[name, "not a file name inside the directory"],
    );

    std::fs::remove_file(&index_path).unwrap();
    expect_err(
        Checkpoint::open(&dir),
        &["model.safetensors.index.json", "not a checkpoint"],
    );
}

/// `a`'s config.json with the JSON edited.
fn config_with(edit: impl FnOnce(&mut Value)) -> ewam::Result<Qwen3VlConfig> {
    let text = std::fs::read_to_string(fixture_dir("a").join("config.json")).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    edit(&mut v);
    Qwen3VlConfig::from_json_validated(&v.to_string())
}

/// A bad-config case: name, edit of `a`'s JSON, what the error must say.
type BadConfig = (&'static str, fn(&mut Value), &'static [&'static str]);

#[test]
fn config_reads_transformers_layouts_and_names_bad_fields() {
    let a = config_with(|_| {}).unwrap();
    assert_eq!(a.text.mrope_section, [4, 2, 2]);
    assert_eq!(a.text.rope_theta, 5e6);
    assert_eq!(a.vision.deepstack_visual_indexes, vec![1, 3]);
    assert_eq!(a.image_token_id, 420);

    // The published checkpoints' layout: rope_scaling plus rope_theta beside it.
    let old = config_with(|v| {
        let t = &mut v["text_config"];
        let rp = t.as_object_mut().unwrap().remove("rope_parameters").unwrap();
        t["rope_scaling"] = json!({"rope_type": "default", "mrope_section": rp["mrope_section"], "mrope_interleaved": true});
        t["rope_theta"] = json!(5e6);
        v["vision_config"].as_object_mut().unwrap().remove("rope_parameters");
    })
    .unwrap();
    assert_eq!(old, a);

    // to_json round-trips.
    for c in [
        a.clone(),
        Qwen3VlConfig::paper(),
        Qwen3VlConfig::tiny(),
        Qwen3VlConfig::small(),
    ] {
        c.validate().unwrap();
        assert_eq!(Qwen3VlConfig::from_json_validated(&c.to_json()).unwrap(), c);
    }

    let bad: &[BadConfig] = &[
        (
            "sections",
            |v| v["text_config"]["rope_parameters"]["mrope_section"] = json!([4, 2, 1]),
            &[
                "text_config.rope_parameters.mrope_section",
                "head_dim / 2 = 8",
            ],
        ),
        (
            "kv heads",
            |v| v["text_config"]["num_key_value_heads"] = json!(3),
            &["text_config.num_attention_heads", "num_key_value_heads = 3"],
        ),
        (
            "square",
            |v| v["vision_config"]["num_position_embeddings"] = json!(60),
            &["vision_config.num_position_embeddings", "not a square"],
        ),
        (
            "vision act",
            |v| v["vision_config"]["hidden_act"] = json!("relu"),
            &["vision_config.hidden_act", "relu"],
        ),
        (
            "text act",
            |v| v["text_config"]["hidden_act"] = json!("gelu"),
            &["text_config.hidden_act", "gelu"],
        ),
        (
            "vision heads",
            |v| v["vision_config"]["num_heads"] = json!(3),
            &["vision_config.hidden_size", "num_heads = 3"],
        ),
        (
            "out hidden",
            |v| v["vision_config"]["out_hidden_size"] = json!(32),
            &[
                "vision_config.out_hidden_size",
                "text_config.hidden_size = 64",
            ],
        ),
        (
            "deepstack",
            |v| v["vision_config"]["deepstack_visual_indexes"] = json!([1, 4]),
            &["vision_config.deepstack_visual_indexes", "entry 1 is 4"],
        ),
        (
            "type",
            |v| v["text_config"]["hidden_size"] = json!("big"),
            &["text_config.hidden_size", "big"],
        ),
        (
            "rope type",
            |v| v["text_config"]["rope_parameters"]["rope_type"] = json!("yarn"),
            &["text_config.rope_parameters.rope_type", "yarn"],
        ),
        (
            "token",
            |v| v["image_token_id"] = json!(600),
            &["image_token_id", "vocab_size = 512"],
        ),
        (
            "model",
            |v| v["model_type"] = json!("qwen2_vl"),
            &["model_type", "qwen2_vl"],
        ),
    ];
    for (what, edit, needles) in bad {
        println!("bad config: {what}");
        expect_err(config_with(edit), needles);
    }
}

#[test]
fn positions_follow_get_rope_index_and_the_merge_order() {
    let cfg = Qwen3VlConfig::tiny();
    let (img, t) = (cfg.image_token_id, 7u32);
    // text x2, image 1x4x6 (merged 2x3 = 6 tokens), text x1, image 1x2x2 (1 token).
    let mut ids = vec![t, t];
    ids.extend([img; 6]);
    ids.push(t);
    ids.push(img);
    let grids: [Grid; 2] = [[1, 4, 6], [1, 2, 2]];
    let pos = positions::rope_index(&ids, &grids, &cfg).unwrap();
    let want: Vec<[i64; 3]> = vec![
        [0, 0, 0],
        [1, 1, 1],
        [2, 2, 2],
        [2, 2, 3],
        [2, 2, 4],
        [2, 3, 2],
        [2, 3, 3],
        [2, 3, 4],
        [5, 5, 5],
        [6, 6, 6],
    ];
    assert_eq!(pos, want);
    expect_err(
        positions::rope_index(&ids[..9], &grids, &cfg),
        &["1 image-token runs for 2 images"],
    );
    expect_err(
        positions::rope_index(&ids[1..], &grids[1..], &cfg),
        &["run 0", "6 tokens", "merges into 1"],
    );

    // Merge-block order: the 2x2 block (0..1, 0..1) first.
    let rc = positions::patch_positions(&[[1, 4, 4]], 2);
    assert_eq!(&rc[..6], &[[0, 0], [0, 1], [1, 0], [1, 1], [0, 2], [0, 3]]);
    // Bilinear taps at the corners hit the table's corners with weight 1.
    let taps = positions::pos_embed_taps(&[[1, 4, 4]], 8, 2);
    assert_eq!(taps[0].index[0], 0);
    assert_eq!(taps[0].weight, [1.0, 0.0, 0.0, 0.0]);
    let last = taps[15];
    assert_eq!((last.index[0], last.weight[0]), (63, 1.0));
    for tp in &taps {
        let s: f32 = tp.weight.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
    }
    // mRoPE axes interleave t, h, w over the first 3 * section frequencies.
    let axes: Vec<usize> = (0..8)
        .map(|i| positions::mrope_axis(i, [4, 2, 2]))
        .collect();
    assert_eq!(axes, vec![0, 1, 2, 0, 1, 2, 0, 0]);
}

#[test]
fn erf_matches_known_values() {
    for (x, want) in [
        (0.0, 0.0),
        (0.5, 0.520_499_877_813_046_5),
        (1.0, 0.842_700_792_949_714_9),
        (2.0, 0.995_322_265_018_952_7),
        (-3.0, -0.999_977_909_503_001_4),
        (5.5, 0.999_999_999_999_992_6),
    ] {
        let got = erf(x);
        assert!((got - want).abs() < 1e-15, "erf({x}) = {got}, want {want}");
    }
}
