//! The CPU reference model against the seven float64 fixtures (tests/fixtures,
//! README there), through the library and through `ewam infer --cpu`, plus
//! interventions and random weights end to end.

mod common;

use clap::Parser;
use ewam::commands::Cli;
use ewam::files::arrays::read_arrays;
use ewam::kernels::tolerance::rel_l2;
use ewam::kernels::Dtype;
use ewam::models::ewam::call::{CallOptions, Intervention};
use ewam::models::ewam::flow::{Rtc, RtcMode};
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::reference::policy_call;
use ewam::models::ewam::{Config, Weights};

use common::files::{fixture, scratch, CASES};

/// The RTC flags each fixture was computed with (tests/fixtures/README.md).
fn rtc_of(case: &str) -> Option<Rtc> {
    match case {
        "tiny-rtc-inpaint" => Some(Rtc {
            mode: RtcMode::Inpaint,
            horizon: 5,
            beta: 5.0,
        }),
        "tiny-rtc-guided" => Some(Rtc {
            mode: RtcMode::Guided,
            horizon: 5,
            beta: 5.0,
        }),
        _ => None,
    }
}

fn cli_flags(case: &str) -> Vec<&'static str> {
    match case {
        "tiny-rtc-inpaint" => vec!["--rtc", "inpaint", "--rtc-horizon", "5"],
        "tiny-rtc-guided" => vec!["--rtc", "guided", "--rtc-horizon", "5", "--rtc-beta", "5"],
        _ => vec![],
    }
}

/// Relative L2 error of every expected output; all must be < 1e-4.
fn compare(case: &str, got: &ewam::files::arrays::Arrays) -> Vec<(String, f64)> {
    let want = read_arrays(&fixture(case, "expected")).unwrap();
    let mut errs = Vec::new();
    for (name, w) in &want {
        let g = got
            .get(name)
            .unwrap_or_else(|| panic!("{case}: no output `{name}`"));
        assert_eq!(g.shape, w.shape, "{case}: shape of `{name}`");
        if let Some(want_ids) = w.as_i32() {
            // Generated ids (SPEC 12): exact.
            assert_eq!(g.as_i32(), Some(want_ids), "{case}: `{name}` differs");
            errs.push((name.clone(), 0.0));
            continue;
        }
        let e = rel_l2(g.as_f32().unwrap(), w.as_f32().unwrap());
        println!("{case:18} {name:22} rel L2 {e:.2e}");
        errs.push((name.clone(), e));
    }
    let queries = want.contains_key("attention.allocation_queries");
    let subtask = 2 * want.contains_key("subtask.tokens") as usize;
    assert_eq!(
        want.len(),
        4 + queries as usize + subtask,
        "{case}: the fixture holds four outputs (and the allocation of every query stream)"
    );
    errs
}

/// Guards the whole CPU model: every output of every fixture.
#[test]
fn reference_matches_every_fixture() {
    for case in CASES {
        let w = Weights::load(fixture(case, "model")).unwrap();
        let inputs = Inputs::read(&fixture(case, "inputs"), &w.config, 0).unwrap();
        let opts = CallOptions {
            steps: 5,
            telemetry: true,
            interventions: vec![],
            rtc: rtc_of(case),
            ..Default::default()
        };
        let out = policy_call(&w, &inputs, &opts).unwrap();
        for (name, e) in compare(case, &out.to_arrays(&w.config)) {
            assert!(e < 1e-4, "{case}: `{name}` rel L2 {e:.3e}");
        }
    }
}

/// Guards the CLI plumbing: `ewam infer --cpu` writes the same outputs.
#[test]
fn cli_infer_cpu_matches_the_fixtures() {
    let dir = scratch("cli_infer");
    for case in ["tiny-full", "tiny-rtc-guided"] {
        let out = dir.join(format!("{case}.safetensors"));
        let (m, i) = (fixture(case, "model"), fixture(case, "inputs"));
        let mut argv = vec![
            "ewam".to_string(),
            "infer".into(),
            "--weights".into(),
            m.display().to_string(),
            "--inputs".into(),
            i.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--steps".into(),
            "5".into(),
            "--cpu".into(),
            "--attention-allocation".into(),
        ];
        argv.extend(cli_flags(case).iter().map(|s| s.to_string()));
        ewam::commands::run(Cli::try_parse_from(argv).unwrap()).unwrap();
        let got = read_arrays(&out).unwrap();
        for (name, e) in compare(case, &got) {
            assert!(e < 1e-4, "{case}: `{name}` rel L2 {e:.3e}");
        }
    }
}

/// Guards "nothing is written to --out on any error".
#[test]
fn failed_infer_writes_nothing() {
    let dir = scratch("failed_infer");
    let out = dir.join("out.safetensors");
    let m = fixture("tiny-isolated", "model").display().to_string();
    let i = fixture("tiny-isolated", "inputs").display().to_string();
    let o = out.display().to_string();
    let base = [
        "ewam",
        "infer",
        "--weights",
        &m,
        "--inputs",
        &i,
        "--out",
        &o,
    ];
    let bad: &[&[&str]] = &[
        &["--cpu", "--intervene", "pixels@0-1"],
        &["--cpu", "--intervene", "future@0-3"],
        &["--cpu", "--rtc", "inpaint", "--rtc-horizon", "5"], // no rtc.prefix in these inputs
        &["--cpu", "--rtc", "guided"],                        // no horizon
        &["--cpu", "--rtc-beta", "3"],                        // no --rtc
        &["--cpu", "--steps", "0"],
    ];
    for extra in bad {
        let argv: Vec<&str> = base.iter().chain(extra.iter()).copied().collect();
        let e = ewam::commands::run(Cli::try_parse_from(&argv).unwrap()).unwrap_err();
        println!("{extra:?}: {e}");
        assert!(!out.exists(), "{extra:?} left an output file");
        assert_eq!(
            std::fs::read_dir(&dir).unwrap().count(),
            0,
            "{extra:?} left a file"
        );
    }
}

/// Guards intervention semantics: with VL and video hidden from action
/// queries in every block, all their attention mass is on action keys.
#[test]
fn hiding_everything_but_action_gives_action_allocation_one() {
    let w = Weights::load(fixture("tiny-isolated", "model")).unwrap();
    let inputs = Inputs::read(&fixture("tiny-isolated", "inputs"), &w.config, 0).unwrap();
    let all = Intervention::parse("vl,video@0-2", w.config.layers).unwrap();
    let opts = CallOptions {
        steps: 2,
        telemetry: true,
        interventions: vec![all],
        rtc: None,
        ..Default::default()
    };
    let out = policy_call(&w, &inputs, &opts).unwrap();
    let alloc = out.allocation.unwrap();
    assert_eq!(alloc.len(), 2 * 2 * 3 * 5);
    for r in alloc.chunks_exact(5) {
        assert_eq!(&r[..4], &[0.0; 4]);
        assert!((r[4] - 1.0).abs() < 1e-6, "{r:?}");
    }

    // Hiding the future in one block changes the action but no video output.
    let base = policy_call(
        &w,
        &inputs,
        &CallOptions {
            interventions: vec![],
            ..opts.clone()
        },
    )
    .unwrap();
    let fut = Intervention::parse("future@1", w.config.layers).unwrap();
    let hid = policy_call(
        &w,
        &inputs,
        &CallOptions {
            interventions: vec![fut],
            ..opts
        },
    )
    .unwrap();
    assert!(rel_l2(&hid.action, &base.action) > 1e-4);
    assert_eq!(hid.future_latent, base.future_latent);
    let (a, b) = (hid.allocation.unwrap(), base.allocation.unwrap());
    // allocation [B = 2, steps = 2, layers = 3, 5]
    for s in 0..2 * 2 {
        assert_eq!(
            a[(s * 3 + 1) * 5 + 3],
            0.0,
            "future mass in the hidden block"
        );
    }
    for sample in 0..2 {
        let i = sample * 30; // step 0, block 0: before the intervention acts
        assert_eq!(&a[i..i + 5], &b[i..i + 5], "block 0 of step 0 is untouched");
    }
}

/// Guards init-weights + synthetic inputs + the reference end to end on the
/// tiny preset in every storage dtype: finite, non-trivial outputs.
#[test]
fn random_tiny_weights_run_end_to_end() {
    let cfg = Config::tiny();
    let inputs = Inputs::synthetic(&cfg, 3, 7, 11);
    for dt in [Dtype::F32, Dtype::F16, Dtype::BF16] {
        let w = Weights::random(&cfg, 5, dt).unwrap();
        let out = policy_call(&w, &inputs, &CallOptions::default()).unwrap();
        for (name, v) in [
            ("action", &out.action),
            ("video", &out.future_latent),
            ("phase", &out.phase),
        ] {
            assert!(v.iter().all(|x| x.is_finite()), "{dt} {name}");
            let rms = (v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
            assert!(rms > 1e-3 && rms < 1e3, "{dt} {name} rms {rms}");
        }
    }
}

/// The `small` preset's outputs stay finite and O(1) with random weights
/// (slow on the CPU: `cargo test -- --ignored`).
#[test]
#[ignore]
fn random_small_weights_stay_order_one() {
    let cfg = Config::small();
    let w = Weights::random(&cfg, 1, Dtype::F32).unwrap();
    let inputs = Inputs::synthetic(&cfg, 1, 192, 2);
    let out = policy_call(
        &w,
        &inputs,
        &CallOptions {
            steps: 2,
            ..Default::default()
        },
    )
    .unwrap();
    for (name, v) in [("action", &out.action), ("video", &out.future_latent)] {
        let rms = (v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        println!("{name} rms {rms:.3}");
        assert!(
            v.iter().all(|x| x.is_finite()) && rms > 1e-2 && rms < 1e2,
            "{name} rms {rms}"
        );
    }
}

/// Guards the shape bookkeeping of config corners no fixture covers:
/// temporal patches, no registers, no phase head, no action rope, VL rope,
/// full mode with cross-attention. (Cross-checked once against
/// tools/ewam_ref.py for the temporal-patch case; see docs/DECISIONS.md.)
#[test]
fn config_corners_run() {
    use ewam::models::ewam::{ActionRope, ConditionAttention, VlRope};
    let mut variants = Vec::new();
    let mut c = Config::tiny();
    c.video.patch = [2, 2, 2];
    c.video.cond_frames = 2;
    c.video.future_frames = 4;
    c.video.condition_attention = ConditionAttention::Full;
    c.video.cross_attn = true;
    c.action.registers = 0;
    c.action.phase_head_dim = 0;
    c.action.rope = ActionRope::None;
    variants.push(c);
    let mut c = Config::tiny();
    c.vl.rope = VlRope::OneD;
    c.heads = 4;
    c.head_dim = 6;
    variants.push(c);
    for cfg in variants {
        cfg.validate().unwrap();
        let w = Weights::random(&cfg, 9, Dtype::F32).unwrap();
        let inputs = Inputs::synthetic(&cfg, 2, 5, 4);
        let opts = CallOptions {
            steps: 2,
            telemetry: true,
            ..Default::default()
        };
        let out = policy_call(&w, &inputs, &opts).unwrap();
        assert_eq!(out.action.len(), 2 * cfg.chunk_len());
        assert_eq!(out.future_latent.len(), 2 * cfg.future_latent_len());
        assert!(out
            .action
            .iter()
            .chain(&out.future_latent)
            .all(|x| x.is_finite()));
        if cfg.action.phase_head_dim == 0 {
            assert_eq!(out.phase, vec![0.0, 0.0]);
        }
        let alloc = out.allocation.unwrap();
        for r in alloc.chunks_exact(5) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }
}
