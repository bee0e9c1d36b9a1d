//! The Qwen3-VL GPU forward against transformers (float32) on every
//! fixture of `tests/fixtures/qwen3vl` (`tools/qwen3vl_fixtures.py`):
//! SPEC section 11's tolerance, rel-L2 <= 1e-4 per hidden-state layer
//! (the DeepStack layers included), and the token ids exactly.

mod common;

use std::path::{Path, PathBuf};

use ewam::models::qwen3vl::engine::VlEngine;
use ewam::models::qwen3vl::image::Rgb8;
use safetensors::SafeTensors;

/// SPEC section 11: f32 path against transformers in float32.
const REL_L2: f64 = 1e-4;

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen3vl");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("expected.safetensors").is_file())
        .collect();
    dirs.sort();
    assert!(
        dirs.len() >= 2,
        "expected at least two fixtures in {root:?}"
    );
    dirs
}

fn images(dir: &Path) -> Vec<Rgb8> {
    (0..)
        .map(|i| dir.join(format!("image{i}.png")))
        .take_while(|p| p.is_file())
        .map(|p| Rgb8::from_file(&p).unwrap())
        .collect()
}

fn f32s(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap();
    let v = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    (t.shape().to_vec(), v)
}

/// `(rel-L2, worst index, |error| there)` of `got` against `want`.
fn rel_l2(got: &[f32], want: &[f32]) -> (f64, usize, f64) {
    assert_eq!(got.len(), want.len());
    let (mut num, mut den, mut worst, mut wi) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let e = (g as f64 - w as f64).abs();
        num += e * e;
        den += (w as f64) * (w as f64);
        if e > worst || e.is_nan() {
            worst = e;
            wi = i;
        }
    }
    ((num / den.max(1e-300)).sqrt(), wi, worst)
}

#[test]
fn gpu_hidden_states_match_transformers() {
    let Some(ctx) = common::ctx() else { return };
    check_fixtures(ctx, REL_L2);
}

/// The f16 precision (matrix units: f16 operands, f32 accumulation, weights
/// held as f16) within the policy's f16 tolerance
/// ([`ewam::call::F16_REL_L2`]; measured on Mesa 26's lavapipe at 7e-4 to
/// 9e-4 per layer); needs cooperative matrices.
#[test]
fn f16_precision_on_the_matrix_units_stays_within_its_tolerance() {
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
    let f16 = ewam::Context::new()
        .and_then(|c| c.with_precision(ewam::kernels::Precision::F16))
        .unwrap();
    check_fixtures(&f16, ewam::call::F16_REL_L2);
}

fn check_fixtures(ctx: &ewam::Context, tol: f64) {
    for dir in fixtures() {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        let engine = VlEngine::open(ctx, &dir, false).unwrap();
        let prompt = std::fs::read_to_string(dir.join("prompt.txt")).unwrap();
        let req = engine
            .prepare(&images(&dir), prompt.trim_end_matches('\n'))
            .unwrap();
        let out = engine.run(ctx, &req).unwrap();
        let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let tokens: Vec<u32> = st
            .tensor("vl.tokens")
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as u32)
            .collect();
        assert_eq!(out.tokens, tokens, "{name}: token ids");
        let (shape, want) = f32s(&st, "vl.hidden");
        let (l, n, d) = (shape[1], shape[2], shape[3]);
        assert_eq!(out.hidden.len(), l * n * d, "{name}: hidden size");
        for layer in 0..l {
            let r = layer * n * d..(layer + 1) * n * d;
            let (e, wi, worst) = rel_l2(&out.hidden[r.clone()], &want[r]);
            eprintln!(
                "{name} layer {layer}: rel-L2 {e:.2e} (worst |err| {worst:.2e} at token {}, col {})",
                wi / d,
                wi % d
            );
            assert!(e <= tol, "{name} layer {layer}: rel-L2 {e:.3e} > {tol:e}");
        }
    }
}
