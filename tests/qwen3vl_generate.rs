//! Greedy generation of Qwen3-VL (SPEC section 12) against transformers'
//! `generate(do_sample=False, max_new_tokens=16)` on the fixtures of
//! `tools/qwen3vl_generate_fixtures.py` (`generate-a`: tied head, one image;
//! `generate-b`: untied `lm_head`, sharded, two images): the GPU's ids
//! (one submission with the prompt) and the CPU reference's are exactly
//! transformers', the first position's logits within rel-L2 1e-4; the stop
//! ids of `generation_config.json` end generation before the end token; the
//! prompt's hidden states are those of a call without generation.

mod common;

use std::path::{Path, PathBuf};

use common::cli::{fails, ok, p};
use ewam::files::arrays::read_arrays;
use ewam::images::Rgb8;
use ewam::kernels::tolerance::rel_l2;
use ewam::models::qwen3vl::engine::VlEngine;
use ewam::models::qwen3vl::{dir::VlDir, image, reference, weights};

const CASES: &[&str] = &["generate-a", "generate-b"];

fn dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/qwen3vl")
        .join(case)
}

fn images(d: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    v.sort();
    v
}

fn prompt(d: &Path) -> String {
    std::fs::read_to_string(d.join("prompt.txt")).unwrap()
}

/// transformers' new ids and first logits.
fn expected(d: &Path) -> (Vec<u32>, Vec<f32>) {
    let a = read_arrays(&d.join("generated.safetensors")).unwrap();
    let ids = a["vl.generated"]
        .as_i32()
        .unwrap()
        .iter()
        .map(|&i| i as u32)
        .collect();
    (ids, a["vl.first_logits"].as_f32().unwrap().to_vec())
}

fn decoded(d: &Path) -> Vec<Rgb8> {
    images(d)
        .iter()
        .map(|p| Rgb8::from_file(p).unwrap())
        .collect()
}

#[test]
fn gpu_generation_equals_transformers_and_keeps_the_hidden_states() {
    let Some(ctx) = common::ctx() else { return };
    for case in CASES {
        let d = dir(case);
        let (want, _) = expected(&d);
        let engine = VlEngine::open(ctx, &d, false).unwrap();
        let req = engine.prepare(&decoded(&d), &prompt(&d)).unwrap();
        let before = ctx.submissions();
        let (out, got) = engine.generate(ctx, &req, 16).unwrap();
        let submissions = ctx.submissions() - before;
        assert_eq!(got, want, "{case}: generated ids");
        let plain = engine.run(ctx, &req).unwrap();
        assert_eq!(
            out.hidden, plain.hidden,
            "{case}: the prompt's hidden states changed"
        );
        eprintln!(
            "{case}: {} ids exact ({submissions} submissions with readbacks)",
            got.len()
        );
    }
}

#[test]
fn cpu_reference_generation_equals_transformers() {
    for case in CASES {
        let d = dir(case);
        let (want, want_logits) = expected(&d);
        let vd = VlDir::open(&d).unwrap();
        let ck = weights::Checkpoint::open_with(&d, vd.cfg.clone()).unwrap();
        let w = weights::load_host(&ck).unwrap();
        let (pixels, grids) = image::preprocess_all(&decoded(&d), &vd.image).unwrap();
        let counts: Vec<usize> = grids
            .iter()
            .map(|&g| image::merged_tokens(g, vd.cfg.vision.spatial_merge_size))
            .collect();
        let pr = vd.tokenizer.prompt(&prompt(&d), &counts).unwrap();
        let (got, logits) =
            reference::generate(&w, &vd.cfg, (&pr.ids, &pixels, &grids), 16, &vd.eos).unwrap();
        assert_eq!(got, want, "{case}: generated ids");
        let e = rel_l2(&logits, &want_logits);
        eprintln!("{case}: first logits rel L2 {e:.2e}");
        assert!(e < 1e-4, "{case}: first logits rel L2 {e:.3e}");
    }
}

/// A copy of `case` whose `generation_config.json` ends generation before
/// the `k`-th id transformers generated.
fn stopping_copy(case: &str, k: usize, scratch: &Path) -> PathBuf {
    let (src, out) = (dir(case), scratch.join(case));
    std::fs::create_dir_all(&out).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), out.join(e.file_name())).unwrap();
    }
    let stop = expected(&src).0[k];
    let cfg = serde_json::json!({ "eos_token_id": [stop] });
    std::fs::write(out.join("generation_config.json"), cfg.to_string()).unwrap();
    out
}

/// `ewam vl --vl D --image ... --prompt P --generate 16 --out OUT [--cpu]`
/// on the images of `d` (named as in `src`): its `vl.generated` ids.
fn cli_ids(d: &Path, src: &Path, cpu: bool, out: &Path) -> Vec<u32> {
    let pr = prompt(src);
    let imgs: Vec<PathBuf> = images(src)
        .iter()
        .map(|i| d.join(i.file_name().unwrap()))
        .collect();
    let mut a: Vec<&str> = vec!["vl", "--vl", p(d), "--prompt", &pr];
    for i in &imgs {
        a.extend(["--image", p(i)]);
    }
    a.extend(["--generate", "16", "--out", p(out)]);
    if cpu {
        a.push("--cpu");
    }
    ok(&a);
    let got = read_arrays(out).unwrap();
    let g = &got["vl.generated"];
    assert_eq!(g.shape[0], 1);
    g.as_i32().unwrap().iter().map(|&i| i as u32).collect()
}

#[test]
fn cli_writes_the_ids_and_stops_before_an_end_id() {
    if common::ctx().is_none() {
        return;
    }
    let scratch = common::files::scratch("vl_generate");
    for case in CASES {
        let d = dir(case);
        let (want, _) = expected(&d);
        // An end id at the first position >= 5 whose id came up nowhere
        // before: the ids before it.
        let stop = (0..want.len())
            .find(|&i| !want[..i].contains(&want[i]) && i >= 5)
            .unwrap();
        let sd = stopping_copy(case, stop, &scratch);
        for (cpu, tag) in [(false, "gpu"), (true, "cpu")] {
            let out = scratch.join(format!("{case}-{tag}.safetensors"));
            assert_eq!(
                cli_ids(&d, &d, cpu, &out),
                want,
                "{case} {tag}: vl.generated"
            );
            let out = scratch.join(format!("{case}-stop-{tag}.safetensors"));
            let got = cli_ids(&sd, &d, cpu, &out);
            assert_eq!(
                got,
                want[..stop],
                "{case} {tag}: stopped before id {}",
                want[stop]
            );
        }
    }
    let d = dir("generate-a");
    let img = images(&d)[0].clone();
    let out = scratch.join("zero.safetensors");
    for n in ["0", "5000"] {
        fails(
            &[
                "vl",
                "--vl",
                p(&d),
                "--image",
                p(&img),
                "--prompt",
                "x",
                "--generate",
                n,
                "--out",
                p(&out),
            ],
            &["--generate"],
        );
    }
    assert!(!out.exists());
}
