//! The Wan2.2 VAE encoder on the graph layer (src/models/wan_vae/forward.rs,
//! engine.rs) against diffusers (tests/fixtures/wan_vae, README there):
//! `mu` and the normalised `cond_latent` of each fixture's image within
//! rel-L2 1e-4 (SPEC's f32 tolerance), every traced intermediate
//! (`enc.patchify` .. `enc.out`) likewise, and the GPU against the CPU
//! reference. Skipped without an adapter.

mod common;

use ewam::files::arrays::{read_arrays, Arrays};
use ewam::images::Rgb8;
use ewam::kernels::tolerance::rel_l2;
use ewam::models::wan_vae::engine::VaeEncoder;
use ewam::models::wan_vae::reference::{self, Feature};
use ewam::models::wan_vae::weights::{load_host_encoder, VaeDir};

use common::wan_vae::{assert_f16, case_dir, check_f32, CASES, TOL};

/// Compare a feature against a `[1, C, 1, h, w]` expected tensor; print and
/// return the error.
fn check(case: &str, what: &str, got: &Feature, want: &Arrays) -> f64 {
    check_f32(case, what, &got.data, &[1, got.c, 1, got.h, got.w], want)
}

#[test]
fn gpu_encoder_matches_diffusers_on_every_fixture() {
    let Some(ctx) = common::ctx() else { return };
    let mut worst: f64 = 0.0;
    for case in CASES {
        let dir = case_dir(case);
        let enc = VaeEncoder::open(ctx, &dir).unwrap_or_else(|e| panic!("{case}: {e}"));
        let want = read_arrays(&dir.join("expected.safetensors")).unwrap();
        let png = Rgb8::from_file(dir.join("image.png")).unwrap();
        let image = reference::image_from_rgb8(&enc.cfg, &png).unwrap();
        let (got, trace) = enc
            .encode_trace(ctx, &image)
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        assert_eq!(trace.len(), 4 + enc.cfg.dim_mult.len(), "{case}: trace");
        for (name, f) in &trace {
            check(case, name, f, &want);
        }
        let plain = enc.encode(ctx, &image).unwrap();
        assert_eq!(
            plain.cond_latent, got.cond_latent,
            "{case}: encode == encode_trace"
        );
        worst = worst.max(check(case, "mu", &got.mu, &want));
        worst = worst.max(check(case, "cond_latent", &got.cond_latent, &want));

        let vae = VaeDir::open(&dir).unwrap();
        let host = load_host_encoder(&vae).unwrap();
        let cpu = reference::encode_trace(&enc.cfg, &host, &image).unwrap();
        let e = rel_l2(&got.cond_latent.data, &cpu.cond_latent.data);
        println!("{case}  gpu cond_latent vs CPU reference rel L2 {e:.2e}");
        assert!(e < TOL, "{case}: GPU vs CPU rel L2 {e:.3e}");
    }
    println!("worst rel L2 of mu / cond_latent over {CASES:?}: {worst:.2e} (tolerance {TOL:e})");
}

#[test]
fn gpu_encoder_rejects_bad_sizes() {
    let Some(ctx) = common::ctx() else { return };
    let enc = VaeEncoder::open(ctx, &case_dir("a")).unwrap();
    // 40 is not a multiple of the 16x spatial factor.
    let err = enc.build_plan(ctx, 40, 64).expect_err("40x64 must fail");
    println!("40x64: {err}");
    let plan = enc.build_plan(ctx, 64, 96).unwrap();
    let small = Feature::zeros(3, 32, 32);
    let err = enc.run(ctx, &plan, &small).expect_err("wrong size");
    assert!(err.to_string().contains("image"), "{err}");
    assert!(VaeEncoder::open(ctx, &case_dir("missing")).is_err());
}

/// The f16 precision (weights held as f16, f16 operands on the matrix units
/// where the adapter has them, f32 accumulation): `mu` and `cond_latent`
/// of every fixture within the policy's f16 tolerance
/// ([`ewam::models::ewam::call::F16_REL_L2`]) of diffusers' float32; needs cooperative
/// matrices (CI runs it on Mesa 26's lavapipe).
#[test]
fn f16_precision_stays_within_its_tolerance() {
    let Some(ctx) = common::gpu::f16_ctx() else {
        return;
    };
    for case in CASES {
        let dir = case_dir(case);
        let enc = VaeEncoder::open(&ctx, &dir).unwrap_or_else(|e| panic!("{case}: {e}"));
        let want = read_arrays(&dir.join("expected.safetensors")).unwrap();
        let png = Rgb8::from_file(dir.join("image.png")).unwrap();
        let image = reference::image_from_rgb8(&enc.cfg, &png).unwrap();
        let got = enc.encode(&ctx, &image).unwrap();
        for (what, f) in [("mu", &got.mu), ("cond_latent", &got.cond_latent)] {
            assert_f16(case, what, &f.data, &want);
        }
    }
}
