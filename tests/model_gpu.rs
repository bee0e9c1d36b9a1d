//! The GPU graph executor against the reference fixtures (through the real
//! `ewam infer` binary) and against the CPU reference model across a sweep
//! of shapes, head dims, batch sizes, both condition modes, cross-attention,
//! weight dtypes, both RTC modes, interventions and telemetry; the caches
//! against recomputation; determinism; and bad input at the plan and CLI.
//! The `ewam` children start through [`common::command`], so under
//! `tools/mesa-next-run` they run on the same adapter as the test.

mod common;

use std::path::{Path, PathBuf};

use ewam::files::arrays::read_arrays;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::tolerance::rel_l2;
use ewam::kernels::Dtype;
use ewam::models::ewam::call::{CallOptions, Intervention, Outputs};
use ewam::models::ewam::flow::{Rtc, RtcMode};
use ewam::models::ewam::io::{Inputs, RtcInputs};
use ewam::models::ewam::{
    ActionRope, AttentionMask, ConditionAttention, Config, VlRope, WeightFile, Weights,
};
use ewam::Context;
use ewam::{Engine, PlanOptions};

use common::files;

/// SPEC's bar for the fixtures and for GPU vs CPU in f32.
const REL_L2: f64 = 1e-4;

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

fn f32_array(path: &Path, name: &str) -> Vec<f32> {
    let a = read_arrays(path).unwrap();
    a.get(name)
        .unwrap_or_else(|| panic!("{} has no `{name}`", path.display()))
        .as_f32()
        .unwrap()
        .to_vec()
}

/// `ewam --precision P infer --steps 5 --attention-allocation` (plus each
/// case's RTC flags) on the eight fixtures computed by an independent float64
/// implementation, every output held to `tol` (`attention.allocation_queries`
/// too where the fixture holds it: tiny-queries, tiny-bidirectional).
fn infer_fixtures(precision: &str, tol: f64) {
    let dir = files::scratch(&format!("infer_fixtures_{precision}"));
    for case in files::CASES {
        let out = dir.join(format!("{case}.safetensors"));
        let mut cmd = common::command(exe());
        cmd.args(["--precision", precision])
            .args([
                "infer",
                "--steps",
                "5",
                "--attention-allocation",
                "--weights",
            ])
            .arg(files::fixture(case, "model"))
            .arg("--inputs")
            .arg(files::fixture(case, "inputs"))
            .arg("--out")
            .arg(&out);
        match *case {
            "tiny-rtc-inpaint" => {
                cmd.args(["--rtc", "inpaint", "--rtc-horizon", "5"]);
            }
            "tiny-rtc-guided" => {
                cmd.args(["--rtc", "guided", "--rtc-horizon", "5", "--rtc-beta", "5"]);
            }
            _ => {}
        }
        let st = cmd.output().unwrap();
        assert!(
            st.status.success(),
            "{case}: {}",
            String::from_utf8_lossy(&st.stderr)
        );
        let expected = files::fixture(case, "expected");
        let mut names = vec![
            "action",
            "video.future_latent",
            "phase",
            "attention.allocation",
        ];
        if read_arrays(&expected)
            .unwrap()
            .contains_key("attention.allocation_queries")
        {
            names.push("attention.allocation_queries");
        }
        let (got_arrays, want_arrays) =
            (read_arrays(&out).unwrap(), read_arrays(&expected).unwrap());
        for name in ["subtask.tokens", "subtask.length"] {
            let Some(w) = want_arrays.get(name) else {
                continue;
            };
            let g = got_arrays
                .get(name)
                .unwrap_or_else(|| panic!("{case}: no `{name}`"));
            assert_eq!(
                (&g.shape, g.as_i32()),
                (&w.shape, w.as_i32()),
                "{precision} {case}: `{name}`"
            );
            eprintln!("{precision} {case:<18} {name:<22} exact");
        }
        for name in names {
            let e = rel_l2(&f32_array(&out, name), &f32_array(&expected, name));
            eprintln!("{precision} {case:<18} {name:<22} rel L2 {e:.2e}");
            assert!(
                e < tol,
                "{precision} {case}: `{name}` rel L2 {e:.3e} > {tol:e}"
            );
        }
    }
}

#[test]
fn infer_matches_every_reference_fixture() {
    if common::ctx().is_none() {
        return;
    }
    infer_fixtures("f32", REL_L2);
}

/// The f16 path (matrix units) on every fixture, within its documented
/// tolerance ([`ewam::models::ewam::call::F16_REL_L2`]); needs cooperative matrices.
#[test]
fn infer_on_the_matrix_units_matches_every_fixture_within_the_f16_tolerance() {
    let Some(ctx) = common::ctx() else { return };
    if ewam::kernels::gpu::coop_tile(ctx).is_none() {
        common::skip_unless_required(
            "EWAM_REQUIRE_COOP",
            &format!(
                "no matrix units on {} (run under tools/mesa-next-run)",
                ctx.describe()
            ),
        );
        return;
    }
    infer_fixtures("f16", ewam::models::ewam::call::F16_REL_L2);
}

/// A model variant of the sweep.
struct Variant {
    name: &'static str,
    cfg: Config,
    dtype: Dtype,
    batch: usize,
    vl_tokens: usize,
    call: CallOptions,
    seed: u64,
}

fn tiny() -> Config {
    Config::tiny()
}

fn variants() -> Vec<Variant> {
    let mut v = Vec::new();
    let opts = |steps, telemetry| CallOptions {
        steps,
        telemetry,
        ..Default::default()
    };
    v.push(Variant {
        name: "isolated b1 f32",
        cfg: tiny(),
        dtype: Dtype::F32,
        batch: 1,
        vl_tokens: 9,
        call: opts(3, true),
        seed: 1,
    });
    let mut full = tiny();
    full.video.condition_attention = ConditionAttention::Full;
    v.push(Variant {
        name: "full b3 bf16 interventions",
        cfg: full.clone(),
        dtype: Dtype::BF16,
        batch: 3,
        vl_tokens: 11,
        call: CallOptions {
            interventions: vec![
                Intervention::parse("future@0-1", 3).unwrap(),
                Intervention::parse("vl_image,condition@2", 3).unwrap(),
            ],
            ..opts(3, true)
        },
        seed: 2,
    });
    let mut cross = tiny();
    cross.video.cross_attn = true;
    v.push(Variant {
        name: "isolated cross b2 f16",
        cfg: cross.clone(),
        dtype: Dtype::F16,
        batch: 2,
        vl_tokens: 6,
        call: opts(2, true),
        seed: 3,
    });
    let mut full_cross = full.clone();
    full_cross.video.cross_attn = true;
    v.push(Variant {
        name: "full cross b3 inpaint",
        cfg: full_cross,
        dtype: Dtype::F32,
        batch: 3,
        vl_tokens: 8,
        call: CallOptions {
            rtc: Some(Rtc {
                mode: RtcMode::Inpaint,
                horizon: 4,
                beta: 5.0,
            }),
            ..opts(3, true)
        },
        seed: 4,
    });
    // Other shapes: one 64-wide head, no registers, no action rope, a
    // temporal patch of 2 over 2 condition frames; guided RTC.
    let mut odd = tiny();
    odd.heads = 1;
    odd.head_dim = 64;
    odd.action.registers = 0;
    odd.action.rope = ActionRope::None;
    odd.video.patch = [2, 2, 2];
    odd.video.cond_frames = 2;
    odd.video.future_frames = 2;
    odd.video.latent_width = 4;
    v.push(Variant {
        name: "hd64 patch222 guided b2",
        cfg: odd,
        dtype: Dtype::F32,
        batch: 2,
        vl_tokens: 5,
        call: CallOptions {
            rtc: Some(Rtc {
                mode: RtcMode::Guided,
                horizon: 3,
                beta: 2.0,
            }),
            ..opts(2, true)
        },
        seed: 5,
    });
    // head_dim 128 (the paper's), 4 layers over 2 source layers, more
    // tokens than one attention tile everywhere.
    let mut hd128 = tiny();
    hd128.heads = 1;
    hd128.head_dim = 128;
    hd128.layers = 4;
    hd128.vl.layer_map = vec![0, 1, 1, 0];
    hd128.video.latent_height = 8;
    hd128.video.latent_width = 10;
    hd128.action.phase_head_dim = 0;
    v.push(Variant {
        name: "hd128 4 layers b1 bf16",
        cfg: hd128.clone(),
        dtype: Dtype::BF16,
        batch: 1,
        vl_tokens: 37,
        call: opts(2, true),
        seed: 6,
    });
    // The bidirectional mask (SPEC section 8): VL and condition rows in every
    // step's joint attention; interventions still act on the action queries.
    let mut bi = tiny();
    bi.attention_mask = AttentionMask::Bidirectional;
    v.push(Variant {
        name: "bidirectional b3 bf16 interventions",
        cfg: bi.clone(),
        dtype: Dtype::BF16,
        batch: 3,
        vl_tokens: 11,
        call: CallOptions {
            interventions: vec![
                Intervention::parse("vl@1-2", 3).unwrap(),
                Intervention::parse("future@0", 3).unwrap(),
            ],
            ..opts(3, true)
        },
        seed: 7,
    });
    // ... with cross-attention, VL rope, guided RTC, and VL rows over three
    // query tiles.
    let mut bi_cross = hd128;
    bi_cross.attention_mask = AttentionMask::Bidirectional;
    bi_cross.video.cross_attn = true;
    bi_cross.vl.rope = VlRope::OneD;
    v.push(Variant {
        name: "bidirectional hd128 cross guided b2",
        cfg: bi_cross,
        dtype: Dtype::F32,
        batch: 2,
        vl_tokens: 37,
        call: CallOptions {
            rtc: Some(Rtc {
                mode: RtcMode::Guided,
                horizon: 4,
                beta: 3.0,
            }),
            ..opts(2, true)
        },
        seed: 8,
    });
    v
}

/// Random weights of `cfg` in `dtype`, written to a scratch file.
fn weights_file(dir: &Path, name: &str, cfg: &Config, dtype: Dtype, seed: u64) -> PathBuf {
    let path = dir.join(format!("{}.safetensors", name.replace(' ', "_")));
    ewam::models::ewam::init_weights(cfg, seed, dtype, &path, false).unwrap();
    path
}

/// Synthetic inputs with RTC arrays when the call asks for them.
fn inputs_for(v: &Variant) -> Inputs {
    let mut inp = Inputs::synthetic(&v.cfg, v.batch, v.vl_tokens, v.seed);
    if v.call.rtc.is_some() {
        let mut rng = SplitMix64::new(v.seed + 100);
        let n = v.batch * v.cfg.action.chunk * v.cfg.action.action_dim;
        inp.rtc = Some(RtcInputs {
            prefix: rng.normals(n),
            delay: (0..v.batch).map(|b| (b + 2) % v.cfg.action.chunk).collect(),
        });
    }
    inp
}

fn compare(tag: &str, g: &Outputs, c: &Outputs) {
    let pairs = [
        ("action", &g.action, &c.action),
        ("video.future_latent", &g.future_latent, &c.future_latent),
        ("phase", &g.phase, &c.phase),
    ];
    for (name, a, b) in pairs {
        let e = rel_l2(a, b);
        assert!(e < REL_L2, "{tag}: `{name}` GPU vs CPU rel L2 {e:.3e}");
    }
    let (ga, ca) = (
        g.allocation.as_ref().unwrap(),
        c.allocation.as_ref().unwrap(),
    );
    let e = rel_l2(ga, ca);
    assert!(e < REL_L2, "{tag}: allocation GPU vs CPU rel L2 {e:.3e}");
    let (gq, cq) = (
        g.allocation_queries.as_ref().unwrap(),
        c.allocation_queries.as_ref().unwrap(),
    );
    let eq = rel_l2(gq, cq);
    assert!(
        eq < REL_L2,
        "{tag}: allocation_queries GPU vs CPU rel L2 {eq:.3e}"
    );
    eprintln!(
        "{tag:<36} action {:.1e} video {:.1e} phase {:.1e} allocation {e:.1e} queries {eq:.1e}",
        rel_l2(&g.action, &c.action),
        rel_l2(&g.future_latent, &c.future_latent),
        rel_l2(&g.phase, &c.phase)
    );
}

#[test]
fn gpu_matches_cpu_reference_across_the_sweep() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("gpu_vs_cpu");
    for v in variants() {
        let path = weights_file(&dir, v.name, &v.cfg, v.dtype, v.seed);
        let file = WeightFile::open(&path).unwrap();
        let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
        let inputs = inputs_for(&v);
        let gpu = engine
            .run(&inputs, &v.call)
            .unwrap_or_else(|e| panic!("{}: {e}", v.name));
        let cpu = ewam::models::ewam::reference::policy_call(
            &Weights::from_file(&file).unwrap(),
            &inputs,
            &v.call,
        )
        .unwrap();
        compare(v.name, &gpu, &cpu);
        // Telemetry: every (sample, step, block) sums to 1, hidden sources get 0.
        let a = gpu.allocation.as_ref().unwrap();
        let layers = v.cfg.layers;
        for (i, row) in a.chunks_exact(5).enumerate() {
            let s: f32 = row.iter().sum();
            assert!(
                (s - 1.0).abs() < 1e-4,
                "{}: allocation row {i} sums to {s}",
                v.name
            );
            let block = i % layers;
            let hidden = ewam::models::ewam::call::hidden_sources(&v.call.interventions, block);
            for (src, &h) in hidden.iter().enumerate() {
                if h {
                    assert_eq!(
                        row[src], 0.0,
                        "{}: hidden source {src} has mass in block {block}",
                        v.name
                    );
                }
            }
        }
    }
}

/// The per-call K/V caches (VL, text, isolated condition) give what
/// recomputing those rows at every step gives.
#[test]
fn cached_call_equals_recomputing_every_step() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("cache");
    let mut cfg = tiny();
    cfg.video.cross_attn = true;
    let path = weights_file(&dir, "cache", &cfg, Dtype::F32, 7);
    let file = WeightFile::open(&path).unwrap();
    let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
    let inputs = Inputs::synthetic(&cfg, 2, 7, 7);
    let call = CallOptions {
        steps: 3,
        telemetry: true,
        ..Default::default()
    };
    let (cached, _) = engine
        .run_with(&inputs, &call, PlanOptions::default())
        .unwrap();
    let (recomputed, _) = engine
        .run_with(
            &inputs,
            &call,
            PlanOptions {
                recompute: true,
                ..Default::default()
            },
        )
        .unwrap();
    assert_eq!(cached, recomputed, "cached and recomputed calls differ");
    let plan = engine
        .plan(
            engine.shape_for(&inputs, &call),
            PlanOptions {
                recompute: true,
                ..Default::default()
            },
        )
        .unwrap();
    let plan = plan.lock().unwrap();
    let cached_plan = engine
        .plan(engine.shape_for(&inputs, &call), PlanOptions::default())
        .unwrap();
    let cached_plan = cached_plan.lock().unwrap();
    assert!(
        plan.dispatch_counts().1 > cached_plan.dispatch_counts().1,
        "recompute mode must do more per step"
    );
}

/// Same inputs, seed and adapter: bit-identical outputs, also from a fresh engine.
#[test]
fn calls_are_bit_identical_run_to_run() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("determinism");
    let path = weights_file(&dir, "det", &tiny(), Dtype::BF16, 8);
    let file = WeightFile::open(&path).unwrap();
    let inputs = Inputs::synthetic(&tiny(), 3, 9, 8);
    let call = CallOptions {
        steps: 4,
        telemetry: true,
        ..Default::default()
    };
    let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
    let a = engine.run(&inputs, &call).unwrap();
    let b = engine.run(&inputs, &call).unwrap();
    let c = Engine::new(Context::new().unwrap(), &file, false)
        .unwrap()
        .run(&inputs, &call)
        .unwrap();
    assert_eq!(a, b, "two calls on one plan differ");
    assert_eq!(a, c, "a fresh engine differs");
}

#[test]
fn plan_rejects_inputs_it_was_not_built_for() {
    let Some(_) = common::ctx() else { return };
    let file = WeightFile::open(files::fixture("tiny-isolated", "model")).unwrap();
    let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
    let cfg = engine.config().clone();
    let call = CallOptions {
        steps: 2,
        ..Default::default()
    };
    let inputs = Inputs::synthetic(&cfg, 2, 9, 1);
    let plan = engine
        .plan(engine.shape_for(&inputs, &call), PlanOptions::default())
        .unwrap();
    let mut plan = plan.lock().unwrap();
    let other = Inputs::synthetic(&cfg, 3, 9, 1);
    let e = plan
        .run(&engine.ctx, &other, &call)
        .unwrap_err()
        .to_string();
    assert!(e.contains("batch") && e.contains('3'), "{e}");
    let longer = Inputs::synthetic(&cfg, 2, 12, 1);
    let e = plan
        .run(&engine.ctx, &longer, &call)
        .unwrap_err()
        .to_string();
    assert!(e.contains("vl.hidden") && e.contains("12"), "{e}");
    let many = CallOptions {
        steps: 100,
        ..Default::default()
    };
    let e = plan
        .run(&engine.ctx, &inputs, &many)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--steps") && e.contains("100"), "{e}");
}

/// Bad files and inputs at the CLI: a clear error, non-zero exit, and
/// nothing written to the output path.
#[test]
fn cli_errors_write_nothing() {
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("cli_errors");
    let out = dir.join("out.safetensors");
    let truncated = dir.join("truncated.safetensors");
    let bytes = std::fs::read(files::fixture("tiny-isolated", "model")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"not a safetensors file at all").unwrap();
    let nan_inputs = files::edited(
        "tiny-isolated",
        "inputs",
        &dir,
        "nan.safetensors",
        |h, data| {
            let off = h["video.cond_latent"]["data_offsets"][0].as_u64().unwrap() as usize;
            data[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        },
    );
    let good_w = files::fixture("tiny-isolated", "model");
    let good_i = files::fixture("tiny-isolated", "inputs");
    let cases: Vec<(&str, PathBuf, PathBuf, Vec<&str>, &str)> = vec![
        (
            "truncated weights",
            truncated,
            good_i.clone(),
            vec![],
            "truncated",
        ),
        (
            "not safetensors",
            garbage,
            good_i.clone(),
            vec![],
            "garbage.safetensors",
        ),
        (
            "NaN input",
            good_w.clone(),
            nan_inputs,
            vec![],
            "video.cond_latent",
        ),
        (
            "unknown source",
            good_w.clone(),
            good_i.clone(),
            vec!["--intervene", "pixels@0-1"],
            "pixels",
        ),
        (
            "block range",
            good_w.clone(),
            good_i.clone(),
            vec!["--intervene", "future@0-9"],
            "0-9",
        ),
        (
            "rtc without prefix",
            good_w,
            good_i,
            vec!["--rtc", "inpaint", "--rtc-horizon", "4"],
            "rtc",
        ),
    ];
    for (what, w, i, extra, needle) in cases {
        let st = common::command(exe())
            .arg("infer")
            .arg("--weights")
            .arg(&w)
            .arg("--inputs")
            .arg(&i)
            .arg("--out")
            .arg(&out)
            .args(&extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(!st.status.success(), "{what}: exit code 0");
        assert!(
            err.contains(needle),
            "{what}: stderr {err:?} should mention {needle:?}"
        );
        assert!(!out.exists(), "{what}: wrote {}", out.display());
    }
}

/// Capture then inject of a call's own K/V reproduces that call exactly, for
/// every stream in both condition modes and under the bidirectional mask
/// (where every stream's K/V are per step); K/V of another observation change
/// the actions; K/V of another batch size are rejected by name.
#[test]
fn capture_then_inject_reproduces_the_call() {
    use ewam::models::ewam::call::{KvCapture, KvSource};
    use std::sync::Arc;
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("capture_inject");
    let modes = [
        (ConditionAttention::Isolated, AttentionMask::Asymmetric),
        (ConditionAttention::Full, AttentionMask::Asymmetric),
        (ConditionAttention::Isolated, AttentionMask::Bidirectional),
    ];
    for (condition, mask) in modes {
        let mut cfg = tiny();
        cfg.video.condition_attention = condition;
        cfg.attention_mask = mask;
        let mode = format!("{condition:?}/{}", mask.name());
        let path = weights_file(&dir, &mode.replace('/', "-"), &cfg, Dtype::F32, 9);
        let file = WeightFile::open(&path).unwrap();
        let engine = Engine::new(Context::new().unwrap(), &file, false).unwrap();
        let inputs = Inputs::synthetic(&cfg, 2, 8, 9);
        let other = Inputs::synthetic(&cfg, 2, 8, 10);
        for source in [
            KvSource::Future,
            KvSource::Condition,
            KvSource::Action,
            KvSource::Vl,
        ] {
            let tag = format!("{mode} {}", source.name());
            let capture = KvCapture {
                source,
                first_block: 1,
                last_block: 2,
            };
            let call = CallOptions {
                steps: 3,
                telemetry: true,
                capture: Some(capture),
                ..Default::default()
            };
            let base = engine.run(&inputs, &call).unwrap();
            let kv = base
                .captured
                .clone()
                .unwrap_or_else(|| panic!("{tag}: nothing captured"));
            assert!(kv.data.iter().any(|&v| v != 0.0), "{tag}: captured zeros");
            let inject = CallOptions {
                steps: 3,
                telemetry: true,
                inject: Some(Arc::new(kv)),
                ..Default::default()
            };
            let again = engine.run(&inputs, &inject).unwrap();
            assert_eq!(
                again.action, base.action,
                "{tag}: own K/V changed the actions"
            );
            assert_eq!(
                again.future_latent, base.future_latent,
                "{tag}: own K/V changed the video"
            );
            assert_eq!(
                again.allocation, base.allocation,
                "{tag}: own K/V changed the allocation"
            );
            // Counterfactual: the other observation's K/V.
            let foreign = engine.run(&other, &call).unwrap().captured.unwrap();
            let swapped = CallOptions {
                steps: 3,
                inject: Some(Arc::new(foreign)),
                ..Default::default()
            };
            let changed = engine.run(&inputs, &swapped).unwrap();
            let d = rel_l2(&changed.action, &base.action);
            assert!(
                d > 1e-6,
                "{tag}: foreign K/V left the actions unchanged ({d:.1e})"
            );
            eprintln!("{tag:<22} own K/V: identical; foreign K/V: action rel change {d:.3e}");
        }
        // Another batch size does not fit.
        let cap = KvCapture {
            source: KvSource::Future,
            first_block: 0,
            last_block: 0,
        };
        let kv = engine
            .run(
                &Inputs::synthetic(&cfg, 1, 8, 9),
                &CallOptions {
                    steps: 2,
                    capture: Some(cap),
                    ..Default::default()
                },
            )
            .unwrap()
            .captured
            .unwrap();
        let e = engine
            .run(
                &inputs,
                &CallOptions {
                    steps: 2,
                    inject: Some(Arc::new(kv)),
                    ..Default::default()
                },
            )
            .unwrap_err()
            .to_string();
        assert!(e.contains("--inject") && e.contains("rows"), "{e}");
    }
}

/// A capture survives the file round trip; a file from another config is
/// rejected naming `--inject`.
#[test]
fn capture_files_round_trip_and_check_the_config() {
    use ewam::models::ewam::call::{KvCapture, KvData, KvSource};
    let Some(_) = common::ctx() else { return };
    let dir = files::scratch("capture_file");
    let cfg = tiny();
    let path = weights_file(&dir, "cf", &cfg, Dtype::F32, 11);
    let engine = Engine::new(
        Context::new().unwrap(),
        &WeightFile::open(&path).unwrap(),
        false,
    )
    .unwrap();
    let call = CallOptions {
        steps: 2,
        capture: Some(KvCapture {
            source: KvSource::Future,
            first_block: 0,
            last_block: 1,
        }),
        ..Default::default()
    };
    let kv = engine
        .run(&Inputs::synthetic(&cfg, 1, 5, 1), &call)
        .unwrap()
        .captured
        .unwrap();
    let file = dir.join("kv.safetensors");
    kv.write(&file, &cfg).unwrap();
    assert_eq!(KvData::read(&file, &cfg).unwrap(), kv);
    let mut other = cfg.clone();
    other.layers = 2;
    other.vl.layer_map = vec![0, 1];
    let e = KvData::read(&file, &other).unwrap_err().to_string();
    assert!(
        e.contains("--inject") && e.contains("different model config"),
        "{e}"
    );
    let e = KvData::read(&files::fixture("tiny-isolated", "inputs"), &cfg)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--inject") && e.contains("not a K/V capture"),
        "{e}"
    );
}

/// `ewam init-inputs` writes an observation `ewam infer` accepts, and the
/// same seed gives the same file.
#[test]
fn init_inputs_feeds_infer() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("init_inputs");
    let w = files::fixture("tiny-isolated", "model");
    let mk = |name: &str| {
        let p = dir.join(name);
        let st = common::command(exe())
            .args([
                "init-inputs",
                "--batch",
                "2",
                "--vl-tokens",
                "7",
                "--seed",
                "3",
                "--weights",
            ])
            .arg(&w)
            .arg("--out")
            .arg(&p)
            .output()
            .unwrap();
        assert!(
            st.status.success(),
            "{}",
            String::from_utf8_lossy(&st.stderr)
        );
        p
    };
    let (a, b) = (mk("a.safetensors"), mk("b.safetensors"));
    assert_eq!(
        std::fs::read(&a).unwrap(),
        std::fs::read(&b).unwrap(),
        "init-inputs is not deterministic"
    );
    let out = dir.join("out.safetensors");
    let st = common::command(exe())
        .args(["infer", "--steps", "2", "--weights"])
        .arg(&w)
        .arg("--inputs")
        .arg(&a)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    assert_eq!(f32_array(&out, "action").len(), 2 * 16 * 16);
}
