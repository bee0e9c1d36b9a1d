//! `ewam vae encode` and `ewam vae decode` end to end on the diffusers
//! fixtures (`tests/fixtures/wan_vae`): `video.cond_latent` against
//! diffusers' `(encode(x).latent_dist.mode() - mean) / std` within rel-L2
//! 1e-4; the canvas of a policy (`--weights`) and its latent channels; the
//! decoded frames (one and three latent frames) as f32 (`--arrays`) within
//! rel-L2 1e-4 of diffusers' `decode` and as PNGs within one level; no
//! overwrite without `--force`; bad latent files named.

mod common;

use std::path::Path;

use common::cli::{ewam, p};
use common::wan_vae::{case_dir, CASES, TOL};
use ewam::files::arrays::read_arrays;
use ewam::kernels::tolerance::rel_l2;

/// `ewam vae encode --vae FX --image FX/image.png EXTRA.. --out OUT`.
fn encode(fx: &Path, out: &Path, extra: &[&str]) -> (bool, String) {
    let image = fx.join("image.png");
    let mut args = vec!["vae", "encode", "--vae", p(fx), "--image", p(&image)];
    args.extend_from_slice(extra);
    args.extend(["--out", p(out)]);
    ewam(&args)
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
        let (ok, text) = encode(&fx, &out, &[]);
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

/// The fixture's frames `[1, 3, T, H, W]` of `key` as 8-bit levels, frame
/// by frame `[H, W, 3]` (the mapping of `ewam vae decode`).
fn levels(want: &ewam::files::arrays::Arrays, key: &str) -> Vec<Vec<u8>> {
    let x = &want[key];
    let &[_, c, t, h, w] = x.shape.as_slice() else {
        panic!("{key} rank")
    };
    let d = x.as_f32().unwrap();
    (0..t)
        .map(|f| {
            (0..h * w)
                .flat_map(|p| (0..c).map(move |ch| (ch, p)))
                .map(|(ch, p)| ewam::commands::vae::to_u8(d[(ch * t + f) * h * w + p]))
                .collect()
        })
        .collect()
}

/// Read the PNGs `frame_000.png`.. of `dir`; compare with `want` within one
/// level; returns the largest difference.
fn check_pngs(case: &str, dir: &Path, want: &[Vec<u8>], hw: (u32, u32)) -> u8 {
    let mut worst = 0u8;
    for (i, w) in want.iter().enumerate() {
        let path = dir.join(format!("frame_{i:03}.png"));
        let img = image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgb8();
        assert_eq!((img.height(), img.width()), hw, "{case}: size of {path:?}");
        let got = img.into_raw();
        let d = got
            .iter()
            .zip(w)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(
            d <= 1,
            "{case}: {path:?} differs from diffusers by {d} levels"
        );
        worst = worst.max(d);
    }
    assert!(
        !dir.join(format!("frame_{:03}.png", want.len())).exists(),
        "{case}: no extra frame"
    );
    worst
}

#[test]
fn vae_decode_matches_diffusers() {
    if common::ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("vae_decode");
    for case in CASES {
        let fx = case_dir(case);
        let want = read_arrays(&fx.join("expected.safetensors")).unwrap();
        // An infer-like outputs file: the condition latent and 3 future frames.
        let mut arrays = ewam::files::arrays::Arrays::new();
        arrays.insert("video.cond_latent".into(), want["cond_latent"].clone());
        arrays.insert("video.future_latent".into(), want["latent_3"].clone());
        let lat = dir.join(format!("{case}.safetensors"));
        ewam::files::arrays::write_arrays(&lat, &arrays, &Default::default()).unwrap();
        let hw = {
            let s = &want["decoded_3"].shape;
            (s[3] as u32, s[4] as u32)
        };
        // Default key: video.future_latent, 9 frames; the f32 frames too.
        let out = dir.join(format!("{case}-future"));
        let arr = dir.join(format!("{case}-frames.safetensors"));
        let args = [
            "vae",
            "decode",
            "--vae",
            p(&fx),
            "--latent",
            p(&lat),
            "--out",
            p(&out),
            "--arrays",
            p(&arr),
        ];
        let (ok, text) = ewam(&args);
        assert!(ok, "{text}");
        assert!(
            text.contains("9 frames") && text.contains("frame_008.png"),
            "{text}"
        );
        let d3 = check_pngs(case, &out, &levels(&want, "decoded_3"), hw);
        let got = read_arrays(&arr).unwrap();
        let (g, w) = (&got["video.frames"], &want["decoded_3"]);
        assert_eq!(g.shape, w.shape, "{case}: frames shape");
        let e3 = rel_l2(g.as_f32().unwrap(), w.as_f32().unwrap());
        assert!(e3 <= TOL, "{case}: decoded_3 rel-L2 {e3:e}");
        // --key video.cond_latent: one frame.
        let out1 = dir.join(format!("{case}-cond"));
        let arr1 = dir.join(format!("{case}-frame.safetensors"));
        let (ok, text) = ewam(&[
            "vae",
            "decode",
            "--vae",
            p(&fx),
            "--latent",
            p(&lat),
            "--key",
            "video.cond_latent",
            "--out",
            p(&out1),
            "--arrays",
            p(&arr1),
        ]);
        assert!(ok, "{text}");
        let d1 = check_pngs(case, &out1, &levels(&want, "decoded_1"), hw);
        let got = read_arrays(&arr1).unwrap();
        let e1 = rel_l2(
            got["video.frames"].as_f32().unwrap(),
            want["decoded_1"].as_f32().unwrap(),
        );
        assert!(e1 <= TOL, "{case}: decoded_1 rel-L2 {e1:e}");
        eprintln!(
            "fixture {case}: video.frames rel-L2 {e3:.3e} (decoded_3, 9 frames) and {e1:.3e} \
             (decoded_1) against diffusers; PNG levels within {d3} and {d1}"
        );
        // The frames exist: refused without --force, replaced with it.
        let (ok, text) = ewam(&args);
        assert!(
            !ok && text.contains("--force") && text.contains("frame_000.png"),
            "{text}"
        );
        // Only the arrays file in the way: refused too, nothing decoded.
        let fresh = dir.join(format!("{case}-fresh"));
        let mut only_arr = args.to_vec();
        only_arr[7] = p(&fresh);
        let (ok, text) = ewam(&only_arr);
        assert!(
            !ok && text.contains("--arrays") && !fresh.exists(),
            "{text}"
        );
        let mut forced = args.to_vec();
        forced.push("--force");
        let (ok, text) = ewam(&forced);
        assert!(ok, "{text}");
        check_pngs(case, &out, &levels(&want, "decoded_3"), hw);
    }
}

#[test]
fn vae_decode_rejects_bad_latent_files() {
    if common::ctx().is_none() {
        return;
    }
    let dir = common::files::scratch("vae_decode_bad");
    let fx = case_dir("b");
    let want = read_arrays(&fx.join("expected.safetensors")).unwrap();
    let write = |name: &str, key: &str, a: &ewam::files::arrays::Array| {
        let mut arrays = ewam::files::arrays::Arrays::new();
        arrays.insert(key.into(), a.clone());
        let path = dir.join(name);
        ewam::files::arrays::write_arrays(&path, &arrays, &Default::default()).unwrap();
        path
    };
    let decode = |lat: &Path, extra: &[&str]| {
        let out = dir.join("frames");
        let mut args = vec![
            "vae",
            "decode",
            "--vae",
            p(&fx),
            "--latent",
            p(lat),
            "--out",
            p(&out),
        ];
        args.extend_from_slice(extra);
        ewam(&args)
    };
    // No latent key.
    let other = write("other.safetensors", "something", &want["cond_latent"]);
    let (ok, text) = decode(&other, &[]);
    assert!(
        !ok && text.contains("video.future_latent") && text.contains("--key"),
        "{text}"
    );
    let (ok, text) = decode(&other, &["--key", "nothing"]);
    assert!(!ok && text.contains("nothing"), "{text}");
    // Wrong channel count (fixture a's 8-channel latent for b's z_dim 4).
    let a = read_arrays(&case_dir("a").join("expected.safetensors")).unwrap();
    let wrong = write("wrong.safetensors", "video.cond_latent", &a["cond_latent"]);
    let (ok, text) = decode(&wrong, &[]);
    assert!(!ok && text.contains("z_dim"), "{text}");
    // A sample beyond the batch.
    let one = write("one.safetensors", "video.cond_latent", &want["cond_latent"]);
    let (ok, text) = decode(&one, &["--sample", "1"]);
    assert!(
        !ok && text.contains("--sample") && text.contains("batch of 1"),
        "{text}"
    );
    // A rank-4 array.
    let mut flat = want["cond_latent"].clone();
    flat.shape = flat.shape[1..].to_vec();
    let flat = write("flat.safetensors", "video.cond_latent", &flat);
    let (ok, text) = decode(&flat, &[]);
    assert!(!ok && text.contains("[B, z, T, h, w]"), "{text}");
}

/// A canvas past the adapter's buffer limit: an error in the user's terms
/// (the image size, the limit, what to do), not a kernel argument's name
/// alone; likewise a 128 x 128 latent through the decoder. Where the
/// adapter binds buffers of 256 MiB the encode may run, so the errors are
/// asked only of adapters that cannot.
#[test]
fn a_canvas_past_the_adapter_limit_is_named_in_image_terms() {
    let Some(ctx) = common::ctx() else { return };
    use ewam::kernels::Gpu;
    if ctx.limits().max_storage_buffer_binding_size >= 268_435_456 {
        eprintln!("this adapter binds 256 MiB: nothing to refuse");
        return;
    }
    let dir = common::files::scratch("vae_encode_limit");
    let fx = case_dir("a");
    let out = dir.join("out.safetensors");
    let (ok, text) = encode(&fx, &out, &["--height", "4096", "--width", "4096"]);
    assert!(!ok, "{text}");
    for needle in [
        "a 4096 x 4096 image needs a buffer of",
        "max_storage_buffer_binding_size",
        "encode a smaller canvas",
    ] {
        assert!(text.contains(needle), "no {needle:?} in {text}");
    }
    assert!(!out.exists());
    // A 128 x 128 latent through the decoder (its largest buffer is 256 MiB).
    let z = ewam::models::wan_vae::config::WanVaeConfig::load(&fx.join("config.json"))
        .unwrap()
        .z_dim;
    let mut a = ewam::files::arrays::Arrays::new();
    let latent = ewam::files::arrays::Array::f32(&[1, z, 1, 128, 128], vec![0.0; z * 128 * 128]);
    a.insert("video.cond_latent".into(), latent);
    let lat = dir.join("latent.safetensors");
    ewam::files::arrays::write_arrays(&lat, &a, &Default::default()).unwrap();
    let frames = dir.join("frames");
    let (ok, text) = ewam(&[
        "vae",
        "decode",
        "--vae",
        p(&fx),
        "--latent",
        p(&lat),
        "--out",
        p(&frames),
    ]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("a 128 x 128 latent needs a buffer of"),
        "{text}"
    );
    assert!(text.contains("decode a smaller latent"), "{text}");
}
