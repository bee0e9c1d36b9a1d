//! The Qwen3-VL GPU forward against transformers (float32) on every
//! fixture of `tests/fixtures/qwen3vl` (`tools/qwen3vl_fixtures.py`):
//! SPEC section 11's tolerance, rel-L2 <= 1e-4 per hidden-state layer
//! (the DeepStack layers included), and the token ids exactly.

mod common;

use common::qwen3vl::{f32s, fixtures, i32s, images, rel_l2_worst};
use ewam::models::qwen3vl::engine::VlEngine;
use safetensors::SafeTensors;

/// SPEC section 11: f32 path against transformers in float32.
const REL_L2: f64 = 1e-4;

#[test]
fn gpu_hidden_states_match_transformers() {
    let Some(ctx) = common::ctx() else { return };
    check_fixtures(ctx, REL_L2);
}

/// The f16 precision (matrix units: f16 operands, f32 accumulation, weights
/// held as f16) within the policy's f16 tolerance
/// ([`ewam::models::ewam::call::F16_REL_L2`]; measured on Mesa 26's lavapipe at 7e-4 to
/// 9e-4 per layer); needs cooperative matrices.
#[test]
fn f16_precision_on_the_matrix_units_stays_within_its_tolerance() {
    let Some(f16) = common::gpu::f16_ctx() else {
        return;
    };
    check_fixtures(&f16, ewam::models::ewam::call::F16_REL_L2);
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
        let tokens: Vec<u32> = i32s(&st, "vl.tokens").1.iter().map(|&t| t as u32).collect();
        assert_eq!(out.tokens, tokens, "{name}: token ids");
        let (shape, want) = f32s(&st, "vl.hidden");
        let (l, n, d) = (shape[1], shape[2], shape[3]);
        assert_eq!(out.hidden.len(), l * n * d, "{name}: hidden size");
        for layer in 0..l {
            let r = layer * n * d..(layer + 1) * n * d;
            let (e, wi, worst) = rel_l2_worst(&out.hidden[r.clone()], &want[r]);
            eprintln!(
                "{name} layer {layer}: rel-L2 {e:.2e} (worst |err| {worst:.2e} at token {}, col {})",
                wi / d,
                wi % d
            );
            assert!(e <= tol, "{name} layer {layer}: rel-L2 {e:.3e} > {tol:e}");
        }
    }
}
