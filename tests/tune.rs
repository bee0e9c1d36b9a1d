//! The autotuner on the adapter: it picks by measurement (on a software
//! adapter the subgroup GEMM kernel), attention classes too, a deliberately
//! wrong candidate is rejected by its self-check, the winners and their
//! parameters are cached on disk and a second tuner reads them without
//! measuring, and a corrupt cache or a bad `EWAM_TUNE` is a named error. On
//! an adapter with matrix units (the Mesa 26 runner) the space is the
//! matrix-unit family's: override sets, skinny K-sliced kernels, split-K.

mod common;

use std::collections::BTreeMap;

use ewam::kernels::attention::{candidates as attention_candidates, AttentionShape};
use ewam::kernels::gemm::{candidates, gemm_gpu, GemmShape, Strategy};
use ewam::kernels::gemm_tune::check_with;
use ewam::kernels::gpu::{Timed, Tunable};
use ewam::kernels::{Dtype, Gpu, Precision, Result};
use ewam::tune::{TuneMode, Tuner};

fn cache_path(test: &str) -> std::path::PathBuf {
    common::files::scratch(test).join("tune.json")
}

#[test]
fn tuner_picks_by_measurement_and_caches_the_winner() {
    let Some(ctx) = common::ctx() else { return };
    let path = cache_path("tune_cache");
    let shape = GemmShape::new(21, 96, 64, Dtype::BF16, Precision::F32);
    let tuner = Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap();
    let cands = candidates(ctx, &shape);
    assert!(cands.len() >= 3, "tiled configs are always candidates");
    let e = tuner.measure(ctx, &shape).unwrap();
    eprintln!("{}", tuner.report());
    assert_eq!(e.trials.len(), cands.len());
    assert!(!e.params.is_empty() || e.strategy == "subgroup", "{e:?}");
    assert!(
        e.timing == "gpu timestamps" || e.timing == "host clock",
        "{e:?}"
    );
    let best = e
        .trials
        .iter()
        .filter_map(|t| t.ms)
        .fold(f64::INFINITY, f64::min);
    assert_eq!(e.ms, best, "the winner is the fastest trial");
    if ctx.is_software() && ewam::kernels::gpu::subgroup_available(ctx) {
        assert_eq!(
            e.strategy, "subgroup",
            "on a software adapter the subgroup kernel is fastest by measurement"
        );
    }
    // A second tuner on the same file reads the entry and measures nothing,
    // whether it may measure or not.
    for mode in [TuneMode::Cached, TuneMode::Quick] {
        let again = Tuner::new(mode, &path, ctx.adapter_info()).unwrap();
        let got = again.lookup(ctx, &shape).expect("cached entry");
        assert_eq!(got, e.strategy);
        assert!(
            again.measured().is_empty(),
            "{mode:?} retuned a cached class"
        );
    }
    // Off ignores the cache; Cached measures nothing new.
    let off = Tuner::new(TuneMode::Off, &path, ctx.adapter_info()).unwrap();
    assert!(off.lookup(ctx, &shape).is_none());
    let cached = Tuner::new(TuneMode::Cached, &path, ctx.adapter_info()).unwrap();
    let other = GemmShape::new(5, 40, 24, Dtype::F32, Precision::F32);
    assert!(cached.lookup(ctx, &other).is_none());
    assert!(cached.measured().is_empty());
}

#[test]
fn attention_classes_are_measured_once_and_cached() {
    let Some(ctx) = common::ctx() else { return };
    let path = cache_path("tune_attention");
    let shape = AttentionShape {
        heads: 2,
        head_dim: 32,
        kv_f16: false,
        precision: Precision::F32,
        query_tiles: 5,
    };
    let tuner = Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap();
    let got = tuner.lookup(ctx, &shape).expect("a measured winner");
    let e = tuner.entries()[&shape.key()].clone();
    assert_eq!(e.strategy, got);
    assert_eq!(e.trials.len(), attention_candidates(ctx, &shape).len());
    assert!(e.trials.iter().all(|t| t.ms.is_some()), "{e:?}");
    assert_eq!(tuner.measured(), vec![shape.key()]);
    let again = Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap();
    assert_eq!(again.lookup(ctx, &shape), Some(got));
    assert!(
        again.measured().is_empty(),
        "a cached class was measured again"
    );
}

/// A GEMM class with one extra candidate, `broken`: fast and wrong (it
/// drops the bias the launch asks for).
struct WithBroken(GemmShape, Vec<String>);

impl Tunable for WithBroken {
    fn key(&self) -> String {
        self.0.key()
    }
    fn candidates(&self, _gpu: &dyn Gpu) -> Vec<String> {
        self.1.clone()
    }
    fn check(&self, gpu: &dyn Gpu, c: &str) -> Result<f64> {
        if c != "broken" {
            return self.0.check(gpu, c);
        }
        check_with(gpu, &self.0, &|a| {
            let mut a = *a;
            a.bias = None;
            gemm_gpu(gpu, &a)
        })
    }
    fn timing(&self, gpu: &dyn Gpu, c: &str) -> Result<Timed> {
        self.0
            .timing(gpu, if c == "broken" { "tile:t32x32" } else { c })
    }
    fn params(&self, c: &str) -> BTreeMap<String, u32> {
        self.0.params(c)
    }
}

#[test]
fn a_wrong_candidate_is_rejected_by_the_self_check() {
    let Some(ctx) = common::ctx() else { return };
    let path = cache_path("tune_reject");
    let shape = GemmShape::new(16, 40, 32, Dtype::F32, Precision::F32);
    let tuner = Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap();
    let class = WithBroken(shape, vec!["broken".into(), "tile:t32x32".into()]);
    let e = tuner.measure(ctx, &class).unwrap();
    let b = &e.trials[0];
    assert!(b.ms.is_none() && b.check.starts_with("rejected"), "{b:?}");
    assert_eq!(e.strategy, "tile:t32x32");
    assert_eq!(e.params["tm"], 2, "{e:?}");
    // Only wrong candidates: an error, nothing cached.
    let other = GemmShape::new(8, 24, 16, Dtype::F32, Precision::F32);
    let only_broken = WithBroken(other, vec!["broken".into()]);
    let err = tuner.measure(ctx, &only_broken).unwrap_err().to_string();
    assert!(err.contains("no candidate passed the self-check"), "{err}");
    assert!(!tuner.entries().contains_key(&other.key()));
}

/// On the matrix units the tuner searches the family's whole space: tiled
/// override sets, skinny K-sliced kernels and split-K for a skinny GEMM;
/// the winner's parameters go into the cache file and a second tuner reads
/// them back as the same configuration.
#[test]
fn matrix_unit_space_is_tuned_and_its_parameters_cached() {
    let Some(ctx) = common::gpu::f16_ctx() else {
        return;
    };
    let path = cache_path("tune_coop");
    let shape = GemmShape::new(21, 96, 512, Dtype::F16, Precision::F16);
    let cands = shape.candidates(&ctx);
    let has = |p: &dyn Fn(&ewam::kernels::gemm::CoopConfig) -> bool| {
        cands
            .iter()
            .any(|c| matches!(Strategy::parse(c), Some(Strategy::Coop(cfg)) if p(&cfg)))
    };
    assert!(has(&|c| c.kg > 1), "no skinny kernel among {cands:?}");
    assert!(has(&|c| c.split_k > 1), "no split-K among {cands:?}");
    assert!(
        has(&|c| c.slots() >= 4 && c.kg == 1),
        "no multi-subgroup tile among {cands:?}"
    );
    let tuner = Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap();
    let e = tuner.measure(&ctx, &shape).unwrap();
    assert_eq!(e.trials.len(), cands.len());
    assert!(
        e.trials.iter().all(|t| t.ms.is_some()),
        "a correct candidate was rejected: {e:?}"
    );
    let Some(Strategy::Coop(won)) = Strategy::parse(&e.strategy) else {
        panic!("winner {} is not a matrix-unit kernel", e.strategy)
    };
    assert_eq!(e.params["sg_m"], won.sg_m);
    assert_eq!(e.params["split_k"], won.split_k);
    let file = std::fs::read_to_string(&path).unwrap();
    assert!(
        file.contains("\"params\"") && file.contains("\"split_k\""),
        "{file}"
    );
    let again = Tuner::new(TuneMode::Cached, &path, ctx.adapter_info()).unwrap();
    let got = again.lookup(&ctx, &shape).expect("cached");
    assert_eq!(Strategy::parse(&got), Some(Strategy::Coop(won)));
    assert!(again.measured().is_empty());
    let att = AttentionShape {
        heads: 2,
        head_dim: 64,
        kv_f16: false,
        precision: Precision::F16,
        query_tiles: 4,
    };
    let e = tuner.measure(&ctx, &att).unwrap();
    assert!(e.strategy.starts_with("coop"), "{e:?}");
    assert!(
        e.params.contains_key("kb") && e.params.contains_key("sg"),
        "{e:?}"
    );
    eprintln!("{}", tuner.report());
}

#[test]
fn corrupt_cache_and_bad_mode_are_named_errors() {
    let Some(ctx) = common::ctx() else { return };
    let path = cache_path("tune_corrupt");
    std::fs::write(&path, b"{ not json").unwrap();
    let e = Tuner::new(TuneMode::Cached, &path, ctx.adapter_info())
        .unwrap_err()
        .to_string();
    assert!(e.contains("tune.json") && e.contains("tuner cache"), "{e}");
    // Off never reads it.
    Tuner::new(TuneMode::Off, &path, ctx.adapter_info()).unwrap();
    // Through common::command: under a runner (tools/mesa-next-run) the
    // child runs on the same adapter.
    let out = common::command(env!("CARGO_BIN_EXE_ewam"))
        .arg("info")
        .env("EWAM_TUNE", "sometimes")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("EWAM_TUNE"), "{err}");
}

/// The cache is written through a fresh temporary file created exclusively:
/// symbolic links at the old fixed name (`tune.json.tmp`) and at the names
/// this process would try first are never followed (a symlink there once
/// got its target overwritten); two tuners on one cache keep each other's
/// entries.
#[test]
fn cache_writes_follow_no_symlink_and_concurrent_tuners_merge() {
    let Some(ctx) = common::ctx() else { return };
    let path = cache_path("tune_symlink");
    let dir = path.parent().unwrap().to_path_buf();
    let victim = dir.join("victim.txt");
    std::fs::write(&victim, "keep me").unwrap();
    std::os::unix::fs::symlink(&victim, dir.join("tune.json.tmp")).unwrap();
    for n in 0..64 {
        let trap = dir.join(format!(".tune.json.partial-{}-{n}", std::process::id()));
        std::os::unix::fs::symlink(&victim, trap).unwrap();
    }
    let a = GemmShape::new(8, 24, 16, Dtype::F32, Precision::F32);
    let b = GemmShape::new(12, 40, 32, Dtype::F32, Precision::F32);
    let (ta, tb) = (
        Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap(),
        Tuner::new(TuneMode::Quick, &path, ctx.adapter_info()).unwrap(),
    );
    std::thread::scope(|s| {
        s.spawn(|| ta.measure(ctx, &a).unwrap());
        s.spawn(|| tb.measure(ctx, &b).unwrap());
    });
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep me");
    let cached = Tuner::new(TuneMode::Cached, &path, ctx.adapter_info()).unwrap();
    let keys = cached.entries();
    assert!(
        keys.contains_key(&a.key()) && keys.contains_key(&b.key()),
        "{keys:?}"
    );
    assert!(
        !path.with_extension("json.lock").exists(),
        "the lock is released"
    );
}
