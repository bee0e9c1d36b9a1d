//! The bidirectional mask (SPEC section 8) around the model: `init-weights
//! --attention-mask`, the plan's block skipping under both masks (every
//! (query, key) pair of the valid rows visited, no pair of padding), and
//! `ewam bench --attention-mask both`'s comparison and FLOP model. The
//! outputs themselves are checked against the fixtures and the CPU
//! reference in `tests/model_gpu.rs` and `tests/model_reference.rs`.

mod common;

use ewam::commands::bench::flop_model;
use ewam::models::ewam::call::CallOptions;
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::{AttentionMask, Config, Engine, PlanOptions, WeightFile};
use ewam::Context;

use common::files;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

fn run(args: &[&str]) -> std::process::Output {
    common::command(exe()).args(args).output().unwrap()
}

/// `ewam init-weights --preset tiny --seed 5 --out OUT EXTRA...`.
fn init_tiny(out: &str, extra: &[&str]) -> std::process::Output {
    let mut a = vec![
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "5",
        "--out",
        out,
    ];
    a.extend_from_slice(extra);
    run(&a)
}

/// `--attention-mask bidirectional` writes the mask into the config and
/// nothing else changes (the tensors are the same bytes); the default
/// writes the file it always wrote; a bad value is named.
#[test]
fn init_weights_writes_the_mask_and_only_the_mask() {
    let dir = files::scratch("mask_init");
    let p = |n: &str| dir.join(n).display().to_string();
    for (name, extra) in [
        ("plain", vec![]),
        ("asym", vec!["--attention-mask", "asymmetric"]),
        ("bi", vec!["--attention-mask", "bidirectional"]),
    ] {
        let out = p(&format!("{name}.safetensors"));
        let o = init_tiny(&out, &extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |n: &str| std::fs::read(dir.join(n)).unwrap();
    assert_eq!(read("plain.safetensors"), read("asym.safetensors"));
    let (plain, bi) = (
        WeightFile::open(dir.join("plain.safetensors")).unwrap(),
        WeightFile::open(dir.join("bi.safetensors")).unwrap(),
    );
    assert_eq!(plain.config().attention_mask, AttentionMask::Asymmetric);
    assert_eq!(bi.config().attention_mask, AttentionMask::Bidirectional);
    let mut c = bi.config().clone();
    c.attention_mask = AttentionMask::Asymmetric;
    assert_eq!(&c, plain.config(), "only the mask differs");
    let (wp, wb) = (
        ewam::models::ewam::Weights::from_file(&plain).unwrap(),
        ewam::models::ewam::Weights::from_file(&bi).unwrap(),
    );
    for t in plain.tensors() {
        assert_eq!(
            wp.get(&t.name).unwrap(),
            wb.get(&t.name).unwrap(),
            "{}",
            t.name
        );
    }
    let bad = p("bad.safetensors");
    let o = init_tiny(&bad, &["--attention-mask", "causal"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("--attention-mask"),
        "{err}"
    );
    assert!(!dir.join("bad.safetensors").exists());
}

/// Per sample, `T = condition + future + action + valid VL` rows: under the
/// bidirectional mask every one of the `T^2` pairs is visited once per block
/// and no pair of padding (VL lengths differ); under the asymmetric mask
/// (isolated) the joint attention visits `(future) (cond + future) + action
/// T` and the VL pass `nl^2`.
#[test]
fn block_skipping_skips_padding_and_nothing_else() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("mask_pairs");
    let path = dir.join("w.safetensors");
    let cfg = Config::tiny();
    ewam::models::ewam::init_weights(&cfg, 3, ewam::kernels::Dtype::F32, &path, false).unwrap();
    let file = WeightFile::open(&path).unwrap();
    let mut engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
    let inputs = Inputs::synthetic(&cfg, 3, 37, 4); // lengths 37, 36, 35
    let (tc, tf, ta) = (cfg.cond_tokens(), cfg.future_tokens(), cfg.action_tokens());
    let call = CallOptions {
        steps: 2,
        ..Default::default()
    };
    for mask in [AttentionMask::Asymmetric, AttentionMask::Bidirectional] {
        engine.set_attention_mask(mask);
        let plan = engine
            .plan(engine.shape_for(&inputs, &call), PlanOptions::default())
            .unwrap();
        let plan = plan.lock().unwrap();
        let tiles = plan.tile_lists(&inputs).unwrap();
        let pairs = |t: &ewam::kernels::attention::TileList| t.visited_pairs(0).0;
        let (mut joint, mut vl) = (0u64, 0u64);
        for &nl in &inputs.vl_lengths {
            let t = (tc + tf + ta + nl) as u64;
            match mask {
                AttentionMask::Bidirectional => joint += t * t,
                AttentionMask::Asymmetric => {
                    joint += (tf * (tc + tf)) as u64 + ta as u64 * t;
                    vl += (nl * nl) as u64;
                }
            }
        }
        assert_eq!(
            pairs(&tiles.joint),
            joint,
            "{mask:?}: joint attention pairs"
        );
        assert_eq!(
            tiles.vl.as_ref().map_or(0, pairs),
            vl,
            "{mask:?}: VL pass pairs"
        );
        assert_eq!(tiles.cond.is_some(), mask == AttentionMask::Asymmetric);
        // The FLOP model counts exactly those pairs (4 * pairs * heads * head_dim).
        let (once, step) = flop_model(&plan, &inputs).unwrap();
        let gemm = |l: &[ewam::kernels::Dispatch]| l.iter().map(|d| d.flops as f64).sum::<f64>();
        let (once_d, step_d) = plan.dispatch_lists();
        let width = cfg.hd() as f64;
        let layers = cfg.layers as f64;
        assert_eq!(
            step - gemm(step_d),
            4.0 * joint as f64 * width * layers,
            "{mask:?}"
        );
        let cond = match mask {
            AttentionMask::Asymmetric => (3 * tc * tc) as f64,
            AttentionMask::Bidirectional => 0.0,
        };
        let once_att = 4.0 * (vl as f64 + cond) * width * layers;
        assert_eq!(once - gemm(once_d), once_att, "{mask:?}: once");
        eprintln!("{mask:?}: {joint} joint pairs a block, {vl} VL-pass pairs");
    }
}

/// `ewam bench --attention-mask both` measures the two masks on one upload
/// and prints their comparison; the JSON holds both, and the bidirectional
/// model moves the once-per-call work into the steps (its once part has no
/// VL or condition pass left, its step more FLOPs).
#[test]
fn bench_compares_the_masks() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("mask_bench");
    let (w, json) = (dir.join("w.safetensors"), dir.join("bench.json"));
    ewam::models::ewam::init_weights(&Config::tiny(), 2, ewam::kernels::Dtype::F32, &w, false)
        .unwrap();
    let o = run(&[
        "bench",
        "--weights",
        w.to_str().unwrap(),
        "--attention-mask",
        "both",
        "--reps",
        "1",
        "--vl-tokens",
        "9",
        "--json",
        json.to_str().unwrap(),
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.contains("masks, batch 1 steps 5: per-step time asymmetric / bidirectional"),
        "{out}"
    );
    assert!(out.contains("bidirect."), "{out}");
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let r = j["results"].as_array().unwrap();
    assert_eq!(r.len(), 2);
    assert_eq!(r[0]["attention_mask"], "asymmetric");
    assert_eq!(r[1]["attention_mask"], "bidirectional");
    let f = |i: usize, k: &str| r[i][k].as_f64().unwrap();
    assert!(f(1, "flops_per_step") > f(0, "flops_per_step"), "{r:?}");
    assert!(f(1, "flops_once") < f(0, "flops_once"), "{r:?}");
    assert!(
        f(1, "dispatches_per_step") > f(0, "dispatches_per_step"),
        "{r:?}"
    );
    for c in r {
        assert!(c["step_ms"]["min"].as_f64().unwrap() > 0.0, "{c}");
    }
}
