//! The Wan2.2 VAE decoder's CPU reference against diffusers
//! (tests/fixtures/wan_vae, written by tools/wan_vae_fixtures.py): for every
//! fixture, `decoded_1` (the encoder's normalised latent, one latent frame)
//! and `decoded_3` (three random latent frames, diffusers' causal chunking
//! with the real temporal taps and caches: 9 frames) within rel-L2 1e-4, and
//! the 12-channel output before unpatchify (`dec1.out`). No GPU, no torch.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ewam::io::{read_arrays, Arrays};
use ewam::kernels::tolerance::rel_l2;
use ewam::models::wan_vae::decoder_ref::{denormalise, Clip, Decoder, DecoderDims};
use serde_json::Value;

/// The fixture checkpoints (tools/wan_vae_fixtures.py `FIXTURES`).
const CASES: &[&str] = &["a", "b"];

/// The tolerance of the f32 path against diffusers.
const TOL: f64 = 1e-4;

fn case_dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/wan_vae")
        .join(case)
}

fn usize_field(cfg: &Value, k: &str) -> usize {
    cfg[k].as_u64().unwrap_or_else(|| panic!("config `{k}`")) as usize
}

fn f32_list(cfg: &Value, k: &str) -> Vec<f32> {
    cfg[k]
        .as_array()
        .unwrap_or_else(|| panic!("config `{k}`"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect()
}

/// The decoder's fields of a diffusers `config.json`.
fn dims(cfg: &Value) -> DecoderDims {
    let dim = cfg["decoder_base_dim"]
        .as_u64()
        .unwrap_or_else(|| cfg["base_dim"].as_u64().unwrap()) as usize;
    DecoderDims {
        z_dim: usize_field(cfg, "z_dim"),
        dim,
        dim_mult: f32_list(cfg, "dim_mult")
            .iter()
            .map(|&m| m as usize)
            .collect(),
        num_res_blocks: usize_field(cfg, "num_res_blocks"),
        temperal_downsample: cfg["temperal_downsample"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect(),
        out_channels: usize_field(cfg, "out_channels"),
        patch_size: usize_field(cfg, "patch_size"),
    }
}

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
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let dims = dims(&cfg);
    let (mean, std) = (
        f32_list(&cfg, "latents_mean"),
        f32_list(&cfg, "latents_std"),
    );
    let weights = read_arrays(&dir.join("diffusion_pytorch_model.safetensors")).unwrap();
    let want = read_arrays(&dir.join("expected.safetensors")).unwrap();

    let mut seen = BTreeMap::new();
    let mut get = |name: &str, shape: &[usize]| -> ewam::Result<&[f32]> {
        let a = weights
            .get(name)
            .unwrap_or_else(|| panic!("{case}: no `{name}`"));
        assert_eq!(a.shape, shape, "{case}: shape of `{name}`");
        seen.insert(name.to_string(), ());
        Ok(a.as_f32().unwrap())
    };
    let dec = Decoder::from_named(&dims, &mut get).unwrap();
    let unused: Vec<_> = weights
        .keys()
        .filter(|k| {
            (k.starts_with("decoder.") || k.starts_with("post_quant")) && !seen.contains_key(*k)
        })
        .collect();
    assert!(
        unused.is_empty(),
        "{case}: decoder tensors never read: {unused:?}"
    );

    let z1 = denormalise(&clip(&want, "cond_latent"), &mean, &std).unwrap();
    check(
        case,
        "dec1.out",
        &dec.decode_patches(&z1).unwrap(),
        &clip(&want, "dec1.out"),
    );
    check(
        case,
        "decoded_1",
        &dec.decode(&z1, dims.patch_size).unwrap(),
        &clip(&want, "decoded_1"),
    );

    let z3 = denormalise(&clip(&want, "latent_3"), &mean, &std).unwrap();
    assert_eq!(dims.out_frames(3), 9);
    let got = dec.decode(&z3, dims.patch_size).unwrap();
    check(case, "decoded_3", &got, &clip(&want, "decoded_3"));
}

#[test]
fn decoder_matches_diffusers() {
    for case in CASES {
        run_case(case);
    }
}
