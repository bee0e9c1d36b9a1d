//! The kernels' choices on simulated adapters (kernels/profiles.rs: what
//! NVIDIA, AMD RDNA3, Apple M, Intel Arc and lavapipe report through wgpu
//! 30), built on wgpu's noop backend without those adapters, and the plan
//! report (`ewam plan`):
//! - the paper preset on the NVIDIA profile: GEMM classes of 240 rows and
//!   more on workgroup tiles of at least 64 x 64 over at least 4 subgroups,
//!   the action rows on the skinny kernel (or split-K), at most 450
//!   dispatches per step, everything on the matrix units;
//! - AMD (subgroups 32..64) and Apple (4..64, 8x8 only) on the matrix
//!   units, with workgroups sized for the subgroups in force;
//! - Intel's non-square configuration: no matrix units, the SIMT kernels;
//! - the lavapipe profile builds the same launches as the real lavapipe
//!   (under the Mesa 26 runner).
//!
//! Needs no adapter except the last test (skipped without matrix units,
//! failing under `EWAM_REQUIRE_COOP=1`).

mod common;

use common::cli;

use ewam::kernels::coop::{self, lanes};
use ewam::kernels::profiles::{self, AdapterProfile};
use ewam::kernels::{Dtype, Gpu, Precision};
use ewam::models::ewam::{Config, DeviceWeights};
use ewam::models::ewam::{Plan, PlanOptions, PlanReport, PlanShape};
use ewam::Context;

fn profile(name: &str) -> AdapterProfile {
    profiles::profile(name).unwrap_or_else(|| panic!("no profile {name}"))
}

/// The plan report of `preset` at batch `batch` on profile `name`.
fn report(name: &str, preset: &str, batch: usize, precision: Option<Precision>) -> PlanReport {
    let p = profile(name);
    let ctx = Context::for_profile(&p, precision).unwrap();
    let cfg = Config::preset(preset).unwrap();
    let w = DeviceWeights::placeholder(&ctx, &cfg, Dtype::BF16).unwrap();
    let shape = PlanShape {
        batch,
        vl_tokens: 192,
        text_len: 0,
        max_steps: 5,
    };
    let plan = Plan::new(&ctx, &w, shape, PlanOptions::default()).unwrap();
    PlanReport::of(&plan, &ctx, Some(&p))
}

#[test]
fn the_profiles_report_what_their_sources_say() {
    let expect = [
        ("nvidia", Some(16), 32),
        ("amd", Some(16), 64),
        ("apple", Some(8), 32),
        ("intel", None, 32),
        ("lavapipe", Some(8), 8),
    ];
    for (name, side, want_lanes) in expect {
        let p = profile(name);
        assert!(
            p.info.subgroup_min_size <= p.info.subgroup_max_size,
            "{name}"
        );
        assert!(
            !p.source.is_empty() && !p.notes.is_empty(),
            "{name}: cite the source"
        );
        let ctx = Context::for_profile(&p, None).unwrap();
        assert_eq!(ctx.adapter_info().name, p.info.name, "{name}");
        assert_eq!(coop::coop_tile(&ctx), side, "{name}: tile side");
        assert_eq!(
            lanes(&ctx),
            want_lanes,
            "{name}: lanes the kernels size for"
        );
        let default = if side.is_some() {
            Precision::F16
        } else {
            Precision::F32
        };
        assert_eq!(ctx.default_precision(), default, "{name}");
    }
    let intel = Context::for_profile(&profile("intel"), None).unwrap();
    let why = coop::unusable(&intel).expect("intel: matrix units refused");
    assert!(why.contains("square") && why.contains("8x8x16"), "{why}");
    assert!(profiles::profile("riscv").is_none());
}

#[test]
fn paper_on_nvidia_meets_the_tensor_path_targets() {
    let r = report("nvidia", "paper", 1, None);
    assert_eq!(r.precision, "f16");
    assert!(
        r.dispatches_per_step <= 450,
        "{} dispatches per step",
        r.dispatches_per_step
    );
    assert_eq!(r.gemm_matrix_share, 1.0);
    assert_eq!(r.attention_matrix_share, 1.0);
    let mut big = 0;
    for c in r.gemm_classes.iter().chain(&r.gemm_classes_once) {
        assert!(c.matrix_units, "{c:?}");
        if c.m >= 240 {
            big += 1;
            assert!(
                c.wg_tile[0] >= 64 && c.wg_tile[1] >= 64 && c.subgroups >= 4,
                "m >= 240 on a small tile: {c:?}"
            );
        }
        if c.m == 21 {
            assert!(
                c.kernel == "coop-skinny" || c.split_k > 1,
                "action rows not on a skinny kernel: {c:?}"
            );
        }
        assert!(
            c.flops > 0 && c.global_bytes >= c.dram_bytes && c.dram_bytes > 0,
            "{c:?}"
        );
    }
    assert!(big >= 5, "{big} classes of 240 rows or more");
    // The action rows of the paper preset: 21 per sample, every block.
    let action = r.gemm_classes.iter().filter(|c| c.m == 21).count();
    assert_eq!(action, 4, "{:?}", r.gemm_classes);
    let roofline = r.gemm_roofline_ms_per_step.unwrap();
    assert!(roofline > 1.0 && roofline < 20.0, "{roofline} ms");
    eprintln!(
        "paper on nvidia: {} dispatches per step, {} once, GEMM roofline {roofline:.2} ms",
        r.dispatches_per_step, r.dispatches_once
    );
}

#[test]
fn amd_and_apple_run_the_matrix_units() {
    for (name, side) in [("amd", "coop16"), ("apple", "coop8")] {
        let r = report(name, "paper", 1, None);
        assert_eq!(r.precision, "f16", "{name}");
        assert_eq!(r.gemm_matrix_share, 1.0, "{name}");
        assert_eq!(r.attention_matrix_share, 1.0, "{name}");
        for c in &r.gemm_classes {
            assert!(c.config.starts_with(side), "{name}: {c:?}");
        }
        eprintln!("{name}: {} dispatches per step", r.dispatches_per_step);
    }
}

#[test]
fn intel_falls_back_to_the_simt_kernels() {
    let r = report("intel", "small", 1, None);
    assert_eq!(r.precision, "f32");
    assert_eq!(r.gemm_matrix_share, 0.0);
    assert!(r.gemm_classes.iter().all(|c| c.kernel.starts_with("simt")));
    let p = profile("intel");
    let e = Context::for_profile(&p, Some(Precision::F16))
        .unwrap_err()
        .to_string();
    assert!(e.contains("--precision f16") && e.contains("square"), "{e}");
}

/// `ewam plan` prints the report and writes it as JSON; an unknown profile
/// is an error naming the known ones.
#[test]
fn plan_command_writes_the_report() {
    let dir = common::files::scratch("plan-cli");
    let json = dir.join("plan.json");
    let text = cli::ok(&[
        "plan",
        "--preset",
        "small",
        "--adapter-profile",
        "amd",
        "--batch",
        "2",
        "--json",
        cli::p(&json),
    ]);
    assert!(
        text.contains("dispatches per step") && text.contains("coop16:"),
        "{text}"
    );
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["profile"], "amd");
    assert_eq!(v["batch"], 2);
    let c = &v["gemm_classes"][0];
    for field in [
        "m",
        "n",
        "k",
        "count",
        "kernel",
        "matrix_units",
        "wg_tile",
        "subgroups",
        "accumulators",
        "split_k",
        "workgroups",
        "flops",
        "global_bytes",
    ] {
        assert!(!c[field].is_null(), "no `{field}` in {c}");
    }
    cli::fails(
        &["plan", "--adapter-profile", "riscv"],
        &["--adapter-profile", "riscv", "nvidia, amd"],
    );
    cli::fails(
        &[
            "plan",
            "--adapter-profile",
            "nvidia",
            "--json",
            cli::p(&json),
        ],
        &["--json", "exists"],
    );
}

/// The lavapipe profile builds what the real lavapipe builds: the same
/// launches (labels, kernels, workgroups, tiles) for the small preset, so
/// the simulated rows stand for the drivers they were read from.
#[test]
fn the_lavapipe_profile_matches_the_real_lavapipe() {
    let Some(ctx) = common::gpu::coop_ctx() else {
        return;
    };
    let real = Context::new()
        .and_then(|c| c.with_precision(Precision::F16))
        .unwrap();
    let sim = Context::for_profile(&profile("lavapipe"), Some(Precision::F16)).unwrap();
    assert_eq!(lanes(&sim), lanes(ctx));
    let cfg = Config::preset("small").unwrap();
    let shape = PlanShape {
        batch: 2,
        vl_tokens: 40,
        text_len: 0,
        max_steps: 3,
    };
    let launches = |c: &Context| {
        let w = DeviceWeights::placeholder(c, &cfg, Dtype::F32).unwrap();
        let plan = Plan::new(c, &w, shape, PlanOptions::default()).unwrap();
        let (once, step) = plan.dispatch_lists();
        once.iter()
            .chain(step)
            .map(|d| (d.label.clone(), d.variant, d.workgroups, d.tile.clone()))
            .collect::<Vec<_>>()
    };
    let (a, b) = (launches(&real), launches(&sim));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x, y, "real vs profile");
    }
    eprintln!(
        "{} launches identical on {} and the profile",
        a.len(),
        ctx.describe()
    );
}

/// `ewam bench --preset small` on an adapter with matrix units (the Mesa 26
/// runner): every GEMM FLOP and every attention launch on them, the plan
/// block in the JSON, the dispatches of the fused step.
#[test]
fn small_bench_runs_on_the_matrix_units() {
    if common::gpu::coop_ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("bench-coop");
    let json = dir.join("bench.json");
    let text = cli::ok(&[
        "bench",
        "--preset",
        "small",
        "--steps",
        "1",
        "--reps",
        "1",
        "--cache",
        cli::p(&dir),
        "--json",
        cli::p(&json),
    ]);
    assert!(text.contains("host encoding of a call"), "{text}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let r = &v["results"][0];
    let gemm = r["gemm_matrix_share"].as_f64().unwrap();
    let att = r["attention_matrix_share"].as_f64().unwrap();
    assert!(gemm >= 0.95, "{gemm} of GEMM FLOPs on the matrix units");
    assert_eq!(att, 1.0, "attention launches on the matrix units");
    assert_eq!(r["plan"]["precision"], "f16");
    assert_eq!(r["dispatches_per_step"], r["plan"]["dispatches_per_step"]);
    assert!(r["plan"]["gemm_classes"]
        .as_array()
        .unwrap()
        .iter()
        .all(|c| c["matrix_units"] == true));
    eprintln!(
        "small on the matrix units: {} dispatches per step, {:.1}% of GEMM FLOPs",
        r["dispatches_per_step"],
        100.0 * gemm
    );
}
