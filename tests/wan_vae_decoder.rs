//! The Wan2.2 VAE decoder's CPU reference against diffusers
//! (tests/fixtures/wan_vae, written by tools/wan_vae_fixtures.py): for every
//! fixture, `decoded_1` (the encoder's normalised latent, one latent frame)
//! and `decoded_3` (three random latent frames, diffusers' causal chunking
//! with the real temporal taps and caches: 9 frames) within rel-L2 1e-4, and
//! the 12-channel output before unpatchify (`dec1.out`). No GPU, no torch.

mod common;

use ewam::files::arrays::{read_arrays, Arrays};
use ewam::kernels::tolerance::rel_l2;
use ewam::models::wan_vae::decoder_ref::{
    decode_normalised, denormalise, dup_up, unpatchify, Clip, Decoder,
};
use ewam::models::wan_vae::weights::{load_host_decoder, VaeDir};

use common::wan_vae::{case_dir, CASES, TOL};

/// `[1, C, T, H, W]` f32 array as a clip.
fn clip(a: &Arrays, name: &str) -> Clip {
    let x = &a[name];
    let s = &x.shape;
    assert_eq!((s.len(), s[0]), (5, 1), "`{name}` shape {s:?}");
    Clip::from_cthw(x.as_f32().unwrap(), [s[1], s[2], s[3], s[4]]).unwrap()
}

/// Compare and print; returns the error.
fn check(case: &str, what: &str, got: &Clip, want: &Clip) -> f64 {
    assert_eq!(
        (got.c, got.t(), got.h, got.w),
        (want.c, want.t(), want.h, want.w),
        "{case}: shape of {what}"
    );
    let e = rel_l2(&got.to_cthw(), &want.to_cthw());
    println!(
        "{case}  {what:10} [{}, {}, {}, {}]  rel L2 {e:.2e}",
        got.c,
        got.t(),
        got.h,
        got.w
    );
    assert!(e < TOL, "{case}: {what} rel L2 {e:.3e} over {TOL:e}");
    e
}

fn run_case(case: &str) {
    let dir = case_dir(case);
    let vae = VaeDir::open(&dir).unwrap_or_else(|e| panic!("{case}: {e}"));
    let cfg = vae.config().clone();
    let w = load_host_decoder(&vae).unwrap();
    let dec = Decoder::new(&cfg, &w).unwrap();
    let want = read_arrays(&dir.join("expected.safetensors")).unwrap();
    let (mean, std) = (&cfg.latents_mean, &cfg.latents_std);

    // One latent frame: the encoder's normalised latent.
    let z1 = denormalise(&clip(&want, "cond_latent"), mean, std).unwrap();
    let patches = dec.decode_patches(&z1).unwrap();
    check(case, "dec1.out", &patches, &clip(&want, "dec1.out"));
    check(
        case,
        "decoded_1",
        &dec.decode(&z1).unwrap(),
        &clip(&want, "decoded_1"),
    );

    // Three latent frames: 1 + 4 + 4 output frames, real temporal taps.
    assert_eq!(dec.out_frames(3), 9);
    let got = decode_normalised(&cfg, &w, &clip(&want, "latent_3")).unwrap();
    check(case, "decoded_3", &got, &clip(&want, "decoded_3"));
}

#[test]
fn decoder_matches_diffusers() {
    for case in CASES {
        run_case(case);
    }
}

/// `unpatchify` inverts diffusers' `patchify` exactly (channel = c*4 + pw*2 + ph).
#[test]
fn unpatchify_inverts_diffusers_patchify() {
    for case in CASES {
        let want = read_arrays(&case_dir(case).join("expected.safetensors")).unwrap();
        let img = unpatchify(&clip(&want, "enc.patchify"), 2).unwrap();
        assert_eq!(img, clip(&want, "image"), "{case}");
    }
}

/// Bad latents are errors naming what is wrong.
#[test]
fn bad_latents_are_named_errors() {
    let dir = case_dir("b");
    let vae = VaeDir::open(&dir).unwrap();
    let cfg = vae.config().clone();
    let w = load_host_decoder(&vae).unwrap();
    let z = cfg.z_dim;
    let wrong_c = Clip {
        frames: vec![vec![0.0; (z + 1) * 15]],
        ..Clip::new(z + 1, 3, 5)
    };
    let e = decode_normalised(&cfg, &w, &wrong_c)
        .unwrap_err()
        .to_string();
    assert!(e.contains("latent") && e.contains("z_dim"), "{e}");
    let empty = Clip::new(z, 3, 5);
    let e = decode_normalised(&cfg, &w, &empty).unwrap_err().to_string();
    assert!(e.contains("at least one frame"), "{e}");
    let e = Clip::from_cthw(&[0.0; 7], [z, 1, 3, 5])
        .unwrap_err()
        .to_string();
    assert!(e.contains("latent"), "{e}");
    let e = unpatchify(&Clip::new(5, 2, 2), 2).unwrap_err().to_string();
    assert!(e.contains("channels"), "{e}");
}

/// DupUp3D where the widths differ (the fixtures' temporal blocks keep their
/// width, where the frame choice of `first_chunk` is invisible): in 4, out 2,
/// ft 2, one 1x1 frame `x`: `r = 4`, output frame a, channel o = `x[2o + a]`
/// on a 2x2 block (checked against diffusers' `DupUp3D` for in/out 4/2, 2/4,
/// 6/3, 8/8, 3/6 when this was written).
#[test]
fn dup_up_channel_order_and_first_chunk() {
    let x = Clip {
        frames: vec![vec![10.0, 11.0, 12.0, 13.0]],
        ..Clip::new(4, 1, 1)
    };
    let y = dup_up(&x, 2, 2, false).unwrap();
    let block = |a: f32, b: f32| [[a; 4], [b; 4]].concat();
    assert_eq!(y.frames, vec![block(10.0, 12.0), block(11.0, 13.0)]);
    let y = dup_up(&x, 2, 2, true).unwrap();
    assert_eq!((y.t(), y.h, y.w), (1, 2, 2));
    assert_eq!(y.frames, vec![block(11.0, 13.0)]);
    let five = Clip {
        frames: vec![vec![0.0; 5]],
        ..Clip::new(5, 1, 1)
    };
    let e = dup_up(&five, 2, 1, false).unwrap_err().to_string();
    assert!(e.contains("not a multiple of 5"), "{e}");
}
