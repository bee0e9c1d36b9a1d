//! `ewam vae encode` end to end on the diffusers fixtures
//! (`tests/fixtures/wan_vae`): `video.cond_latent` against diffusers'
//! `(encode(x).latent_dist.mode() - mean) / std` within rel-L2 1e-4; the
//! canvas of a policy (`--weights`) and its latent channels.

mod common;

use std::path::Path;

use common::wan_vae::{case_dir, CASES, TOL};
use ewam::io::read_arrays;
use ewam::kernels::tolerance::rel_l2;

fn ewam(args: &[&str]) -> (bool, String) {
    let out = common::command(env!("CARGO_BIN_EXE_ewam"))
        .args(args)
        .output()
        .expect("run ewam");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn vae_encode_matches_diffusers() {
    if common::ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("vae_encode");
    for case in CASES {
        let fx = case_dir(case);
        let out = dir.join(format!("{case}.safetensors"));
        let (ok, text) = ewam(&[
            "vae",
            "encode",
            "--vae",
            p(&fx),
            "--image",
            p(&fx.join("image.png")),
            "--out",
            p(&out),
        ]);
        assert!(ok, "{text}");
        let got = read_arrays(&out).unwrap();
        let want = read_arrays(&fx.join("expected.safetensors")).unwrap();
        let (g, w) = (&got["video.cond_latent"], &want["cond_latent"]);
        assert_eq!(g.shape, w.shape, "{case}: shape");
        let e = rel_l2(g.as_f32().unwrap(), w.as_f32().unwrap());
        eprintln!("fixture {case}: video.cond_latent rel-L2 {e:.3e} against diffusers");
        assert!(e <= TOL, "{case}: rel-L2 {e:e}");
    }
}

#[test]
fn vae_encode_on_a_policy_canvas() {
    if common::ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("vae_canvas");
    let w = dir.join("tiny.safetensors");
    let (ok, text) = ewam(&[
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "1",
        "--out",
        p(&w),
    ]);
    assert!(ok, "{text}");
    // Fixture b (z_dim 4) fits the tiny policy (4 latent channels, 4 x 6
    // latents): its 48 x 80 image is resized to the 64 x 96 canvas.
    let (b, out) = (case_dir("b"), dir.join("b.safetensors"));
    let (ok, text) = ewam(&[
        "vae",
        "encode",
        "--vae",
        p(&b),
        "--image",
        p(&b.join("image.png")),
        "--weights",
        p(&w),
        "--out",
        p(&out),
    ]);
    assert!(ok, "{text}");
    let got = read_arrays(&out).unwrap();
    assert_eq!(got["video.cond_latent"].shape, vec![1, 4, 1, 4, 6]);
    // A random VAE of the preset (init-weights --vae-out) loads strictly
    // and encodes to a finite latent of the same shape.
    let vae = dir.join("vae");
    let (ok, text) = ewam(&[
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "2",
        "--vae-out",
        p(&vae),
    ]);
    assert!(ok, "{text}");
    let out2 = dir.join("random.safetensors");
    let (ok, text) = ewam(&[
        "vae",
        "encode",
        "--vae",
        p(&vae),
        "--image",
        p(&b.join("image.png")),
        "--weights",
        p(&w),
        "--out",
        p(&out2),
    ]);
    assert!(ok, "{text}");
    let lat = read_arrays(&out2).unwrap();
    let lat = &lat["video.cond_latent"];
    assert_eq!(lat.shape, vec![1, 4, 1, 4, 6]);
    assert!(
        lat.as_f32().unwrap().iter().all(|v| v.is_finite()),
        "non-finite latent"
    );
    // Fixture a (z_dim 8) does not: the error names both sides.
    let a = case_dir("a");
    let (ok, text) = ewam(&[
        "vae",
        "encode",
        "--vae",
        p(&a),
        "--image",
        p(&a.join("image.png")),
        "--weights",
        p(&w),
        "--out",
        p(&dir.join("a.safetensors")),
    ]);
    assert!(
        !ok && text.contains("z_dim") && text.contains("latent_channels"),
        "{text}"
    );
    // An image whose size is not a multiple of 16, without a canvas.
    let (ok, text) = ewam(&[
        "vae",
        "encode",
        "--vae",
        p(&a),
        "--image",
        p(&a.join("image.png")),
        "--height",
        "40",
        "--width",
        "64",
        "--out",
        p(&dir.join("c.safetensors")),
    ]);
    assert!(!ok && text.contains("16"), "{text}");
}
