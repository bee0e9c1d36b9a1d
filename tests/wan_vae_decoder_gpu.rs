//! The Wan2.2 VAE decoder on the graph layer (src/models/wan_vae/dec_forward.rs,
//! engine.rs `VaeDecoder`) against diffusers (tests/fixtures/wan_vae, README
//! there) and the CPU reference (decoder_ref.rs): for every fixture,
//! `decoded_1` (one latent frame, the first chunk alone) with every traced
//! intermediate of chunk 0 (`dec1.*`), and `decoded_3` (three latent frames
//! -> 9 frames: diffusers' causal chunking with the real 3x3x3 causal
//! convolutions, their caches and the `Rep` time_conv), all within rel-L2
//! 1e-4; plan reuse (the same plan decodes twice, the caches cleared) and
//! errors naming the tensor. Fails (not skips) under CI without an adapter.

mod common;

use ewam::files::arrays::{read_arrays, Arrays};
use ewam::kernels::tolerance::rel_l2;
use ewam::models::wan_vae::decoder_ref::{decode_normalised, Clip};
use ewam::models::wan_vae::engine::VaeDecoder;
use ewam::models::wan_vae::weights::{load_host_decoder, VaeDir};

use common::wan_vae::{assert_f16, case_dir, check_f32, CASES, TOL};

/// `[1, C, T, H, W]` f32 array: its data and `[C, T, H, W]`.
fn latent(a: &Arrays, name: &str) -> (Vec<f32>, [usize; 4]) {
    let x = &a[name];
    let s = &x.shape;
    assert_eq!((s.len(), s[0]), (5, 1), "`{name}` shape {s:?}");
    (x.as_f32().unwrap().to_vec(), [s[1], s[2], s[3], s[4]])
}

/// Compare a clip against a `[1, C, T, H, W]` expected tensor; print and
/// return the error.
fn check(case: &str, what: &str, got: &Clip, want: &Arrays) -> f64 {
    let shape = [1, got.c, got.t(), got.h, got.w];
    check_f32(case, what, &got.to_cthw(), &shape, want)
}

#[test]
fn gpu_decoder_matches_diffusers_on_every_fixture() {
    let Some(ctx) = common::ctx() else { return };
    let mut worst: f64 = 0.0;
    for case in CASES {
        let dir = case_dir(case);
        let dec = VaeDecoder::open(ctx, &dir).unwrap_or_else(|e| panic!("{case}: {e}"));
        let want = read_arrays(&dir.join("expected.safetensors")).unwrap();
        let vae = VaeDir::open(&dir).unwrap();
        let host = load_host_decoder(&vae).unwrap();

        // One latent frame: the first chunk alone, with its intermediates.
        let (z1, s1) = latent(&want, "cond_latent");
        let (got1, trace) = dec
            .decode_trace(ctx, &z1, s1)
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        assert_eq!(trace.len(), 4 + dec.cfg.dim_mult.len(), "{case}: trace");
        for (name, f) in &trace {
            check(case, name, f, &want);
        }
        worst = worst.max(check(case, "decoded_1", &got1, &want));
        let plain = dec.decode(ctx, &z1, s1).unwrap();
        assert_eq!(plain, got1, "{case}: decode == decode_trace");

        // Three latent frames: 1 + 4 + 4 frames through the later-chunk list.
        let (z3, s3) = latent(&want, "latent_3");
        assert_eq!(dec.out_frames(3), 9);
        let got3 = dec
            .decode(ctx, &z3, s3)
            .unwrap_or_else(|e| panic!("{case}: {e}"));
        worst = worst.max(check(case, "decoded_3", &got3, &want));
        // The cached plan again: the caches are cleared before chunk 0.
        let again = dec.decode(ctx, &z3, s3).unwrap();
        assert_eq!(again, got3, "{case}: a second decode on the same plan");

        let cpu = decode_normalised(&dec.cfg, &host, &Clip::from_cthw(&z3, s3).unwrap()).unwrap();
        let e = rel_l2(&got3.to_cthw(), &cpu.to_cthw());
        println!("{case}  gpu decoded_3 vs CPU reference rel L2 {e:.2e}");
        assert!(e < TOL, "{case}: GPU vs CPU rel L2 {e:.3e}");
        let cpu1 = decode_normalised(&dec.cfg, &host, &Clip::from_cthw(&z1, s1).unwrap()).unwrap();
        let e = rel_l2(&got1.to_cthw(), &cpu1.to_cthw());
        println!("{case}  gpu decoded_1 vs CPU reference rel L2 {e:.2e}");
        assert!(e < TOL, "{case}: GPU vs CPU rel L2 {e:.3e}");
        assert!(
            got3.frames
                .iter()
                .flatten()
                .all(|v| (-1.0..=1.0).contains(v)),
            "{case}: frames clamped to [-1, 1]"
        );
    }
    println!(
        "worst rel L2 of decoded_1 / decoded_3 over {CASES:?}: {worst:.2e} (tolerance {TOL:e})"
    );
}

#[test]
fn gpu_decoder_rejects_bad_latents_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let dec = VaeDecoder::open(ctx, &case_dir("b")).unwrap();
    let z = dec.cfg.z_dim;
    let e = dec
        .decode(ctx, &vec![0.0; (z + 1) * 15], [z + 1, 1, 3, 5])
        .unwrap_err()
        .to_string();
    assert!(e.contains("latent") && e.contains("z_dim"), "{e}");
    let e = dec.decode(ctx, &[], [z, 0, 3, 5]).unwrap_err().to_string();
    assert!(e.contains("at least one frame"), "{e}");
    let e = dec
        .decode(ctx, &[0.0; 7], [z, 1, 3, 5])
        .unwrap_err()
        .to_string();
    assert!(e.contains("latent") && e.contains("values"), "{e}");
    assert!(VaeDecoder::open(ctx, &case_dir("missing")).is_err());
    // A NaN in the latent is an error naming the frames, not black pixels.
    let mut bad = vec![0.25; z * 15];
    bad[7] = f32::NAN;
    let e = dec.decode(ctx, &bad, [z, 1, 3, 5]).unwrap_err().to_string();
    assert!(e.contains("non-finite") && e.contains("frame 0"), "{e}");
}

/// The f16 precision (weights held as f16, f16 operands on the matrix units
/// where the adapter has them, f32 accumulation): `decoded_1` and
/// `decoded_3` (the multi-frame path) of every fixture within the policy's
/// f16 tolerance ([`ewam::models::ewam::call::F16_REL_L2`]) of diffusers' float32; needs
/// cooperative matrices (CI runs it on Mesa 26's lavapipe).
#[test]
fn f16_precision_stays_within_its_tolerance() {
    let Some(ctx) = common::gpu::f16_ctx() else {
        return;
    };
    for case in CASES {
        let dir = case_dir(case);
        let dec = VaeDecoder::open(&ctx, &dir).unwrap_or_else(|e| panic!("{case}: {e}"));
        let want = read_arrays(&dir.join("expected.safetensors")).unwrap();
        for (input, what) in [("cond_latent", "decoded_1"), ("latent_3", "decoded_3")] {
            let (z, s) = latent(&want, input);
            let got = dec.decode(&ctx, &z, s).unwrap();
            assert_f16(case, what, &got.to_cthw(), &want);
        }
    }
}
