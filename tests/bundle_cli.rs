//! `ewam infer --bundle` end to end on a random `tiny` bundle from
//! `ewam init-weights --bundle-out`: the one-submission call (VAE encoder,
//! Qwen3-VL, policy) gives the outputs of the separate commands
//! (`ewam vae encode`, `ewam vl`, then `ewam infer` on the merged inputs)
//! to rel-L2 1e-6, with one image and with two; bundle and flag mistakes
//! are named errors.

mod common;

use std::path::{Path, PathBuf};

use common::cli::{fails, ok, p};
use ewam::files::arrays::{read_arrays, write_arrays, Array, Arrays};
use ewam::kernels::tolerance::rel_l2;

/// A smooth synthetic RGB picture, `h x w`, as PNG.
fn write_png(path: &Path, w: u32, h: u32, shift: u32) {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.push(((x + shift) * 255 / (w + shift)) as u8);
            data.push((y * 255 / h.max(1)) as u8);
            data.push(((x + y + shift) * 97 % 256) as u8);
        }
    }
    let f = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(&data).unwrap();
}

const PROMPT: &str = "put the cup on the plate";
const SEED: &str = "7";

struct Case {
    dir: PathBuf,
    bundle: PathBuf,
    /// The tiny canvas, 64 x 96 (16 x the 4 x 6 latent): no resize for
    /// the VAE, and sides multiples of 32: none for Qwen3-VL either.
    camera: PathBuf,
    /// 64 x 64, a second (wrist) image for Qwen3-VL only.
    wrist: PathBuf,
    /// `action.state [1, 8]`.
    state: PathBuf,
}

fn case(test: &str) -> Case {
    let dir = common::files::scratch(test);
    let bundle = dir.join("bundle");
    ok(&[
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "5",
        "--bundle-out",
        p(&bundle),
    ]);
    let (camera, wrist) = (dir.join("camera.png"), dir.join("wrist.png"));
    write_png(&camera, 96, 64, 0);
    write_png(&wrist, 64, 64, 17);
    let mut a = Arrays::new();
    let state: Vec<f32> = (0..8).map(|i| (i as f32 * 0.37).sin()).collect();
    a.insert("action.state".into(), Array::f32(&[1, 8], state));
    let state = dir.join("state.safetensors");
    write_arrays(&state, &a, &Default::default()).unwrap();
    Case {
        dir,
        bundle,
        camera,
        wrist,
        state,
    }
}

/// The separate commands, then `infer --bundle`, on `images`; every
/// output array agrees (rel-L2 <= 1e-6; integer arrays exactly).
fn separate_equals_bundle(c: &Case, name: &str, images: &[&Path], extra: &Arrays) {
    let d = &c.dir;
    let b = &c.bundle;
    let st = d.join(format!("{name}-state.safetensors"));
    let mut state = read_arrays(&c.state).unwrap();
    state.extend(extra.clone());
    write_arrays(&st, &state, &Default::default()).unwrap();
    let image_args: Vec<&str> = images.iter().flat_map(|i| ["--image", p(i)]).collect();
    // 1. The VAE on the first image at the policy's canvas.
    let cond = d.join(format!("{name}-cond.safetensors"));
    let weights = b.join("ewam.safetensors");
    ok(&[
        "vae",
        "encode",
        "--vae",
        p(&b.join("vae")),
        "--image",
        p(images[0]),
        "--weights",
        p(&weights),
        "--out",
        p(&cond),
    ]);
    // 2. Qwen3-VL on every image and the prompt.
    let vl = d.join(format!("{name}-vl.safetensors"));
    let vl_dir = b.join("vl");
    let vl_args = [&["vl", "--vl", p(&vl_dir)][..], &image_args].concat();
    ok(&[&vl_args[..], &["--prompt", PROMPT, "--out", p(&vl)]].concat());
    // 3. The policy on the merged inputs.
    let mut merged = state.clone();
    let (cond, vl) = (read_arrays(&cond).unwrap(), read_arrays(&vl).unwrap());
    merged.insert(
        "video.cond_latent".into(),
        cond["video.cond_latent"].clone(),
    );
    for k in ["vl.hidden", "vl.image_mask"] {
        merged.insert(k.into(), vl[k].clone());
    }
    let merged_path = d.join(format!("{name}-merged.safetensors"));
    write_arrays(&merged_path, &merged, &Default::default()).unwrap();
    let sep = d.join(format!("{name}-sep.safetensors"));
    ok(&[
        "infer",
        "--weights",
        p(&weights),
        "--inputs",
        p(&merged_path),
        "--seed",
        SEED,
        "--out",
        p(&sep),
    ]);
    // 4. The bundle, one submission.
    let one = d.join(format!("{name}-one.safetensors"));
    let bundle_args = [&["infer", "--bundle", p(b)][..], &image_args].concat();
    let text = ok(&[
        &bundle_args[..],
        &[
            "--prompt",
            PROMPT,
            "--state",
            p(&st),
            "--seed",
            SEED,
            "--out",
            p(&one),
        ],
    ]
    .concat());
    assert!(text.contains("one submission"), "{text}");
    let (want, got) = (read_arrays(&sep).unwrap(), read_arrays(&one).unwrap());
    let names: Vec<&String> = want.keys().collect();
    assert_eq!(
        names,
        got.keys().collect::<Vec<_>>(),
        "{name}: output names"
    );
    for k in names {
        let (w, g) = (&want[k], &got[k]);
        assert_eq!(w.shape, g.shape, "{name}: {k} shape");
        match (w.as_f32(), g.as_f32()) {
            (Some(wv), Some(gv)) => {
                let e = rel_l2(gv, wv);
                eprintln!(
                    "{name}: {k} {:?}: rel-L2 (infer --bundle vs vae encode + vl + infer) {e:.3e}",
                    w.shape
                );
                assert!(e <= 1e-6, "{name}: {k}: rel-L2 {e:e} > 1e-6");
            }
            _ => assert_eq!(w.data, g.data, "{name}: {k}"),
        }
    }
}

#[test]
fn bundle_call_equals_separate_commands() {
    if common::ctx().is_none() {
        return;
    }
    let c = case("bundle_equals_separate");
    separate_equals_bundle(&c, "one-image", &[&c.camera], &Arrays::new());
    // Two images (the wrist camera for Qwen3-VL only), explicit action noise.
    let mut extra = Arrays::new();
    let noise: Vec<f32> = (0..16 * 16).map(|i| (i as f32 * 0.11).cos()).collect();
    extra.insert("action.noise".into(), Array::f32(&[1, 16, 16], noise));
    separate_equals_bundle(&c, "two-images", &[&c.camera, &c.wrist], &extra);
}

/// `infer --bundle BUNDLE --image IMAGE --prompt PROMPT --out OUT EXTRA`.
fn bundle_call<'a>(
    bundle: &'a Path,
    image: &'a Path,
    out: &'a Path,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let call = [
        "infer",
        "--bundle",
        p(bundle),
        "--image",
        p(image),
        "--prompt",
        PROMPT,
        "--out",
        p(out),
    ];
    [&call[..], extra].concat()
}

/// Copy a bundle's files (not its tensors' meaning: they are read as is).
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

/// Set `key` (a path of object keys) in the JSON file `path` to `value`.
fn edit_json(path: &Path, key: &[&str], value: serde_json::Value) {
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let mut at = &mut v;
    for k in &key[..key.len() - 1] {
        at = at.get_mut(*k).unwrap_or_else(|| panic!("{path:?}: no {k}"));
    }
    at[key[key.len() - 1]] = value;
    std::fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

#[test]
fn bundle_mistakes_are_named() {
    let c = case("bundle_mistakes");
    let out = c.dir.join("o.safetensors");
    // The Qwen3-VL width disagrees with the policy's vl.dim: both named.
    let bad_vl = c.dir.join("bad-vl");
    copy_dir(&c.bundle, &bad_vl);
    let cfg = bad_vl.join("vl/config.json");
    edit_json(&cfg, &["text_config", "hidden_size"], 48.into());
    // (The vision merger's width follows, or the config alone is invalid.)
    edit_json(&cfg, &["vision_config", "out_hidden_size"], 48.into());
    fails(
        &bundle_call(&bad_vl, &c.camera, &out, &[]),
        &[
            "vl/config.json",
            "hidden_size = 48",
            "ewam.safetensors",
            "vl.dim = 40",
        ],
    );
    // The VAE's z_dim disagrees with video.latent_channels.
    let bad_vae = c.dir.join("bad-vae");
    copy_dir(&c.bundle, &bad_vae);
    let vae_cfg = bad_vae.join("vae/config.json");
    edit_json(&vae_cfg, &["z_dim"], 8.into());
    for k in ["latents_mean", "latents_std"] {
        edit_json(&vae_cfg, &[k], vec![1.0; 8].into());
    }
    fails(
        &bundle_call(&bad_vae, &c.camera, &out, &[]),
        &["vae/config.json z_dim = 8", "video.latent_channels = 4"],
    );
    // A missing part.
    let no_vae = c.dir.join("no-vae");
    copy_dir(&c.bundle, &no_vae);
    std::fs::remove_dir_all(no_vae.join("vae")).unwrap();
    fails(
        &bundle_call(&no_vae, &c.camera, &out, &[]),
        &["--bundle", "vae/config.json"],
    );
    // --bundle with --weights.
    let w = c.bundle.join("ewam.safetensors");
    fails(
        &bundle_call(&c.bundle, &c.camera, &out, &["--weights", p(&w)]),
        &["--bundle", "--weights"],
    );
    // --bundle with --vl.
    let vl = c.bundle.join("vl");
    fails(
        &bundle_call(&c.bundle, &c.camera, &out, &["--vl", p(&vl)]),
        &["--bundle", "--vl"],
    );
    // The condition latent in the --state file: it comes from the VAE.
    let mut a = read_arrays(&c.state).unwrap();
    a.insert(
        "video.cond_latent".into(),
        Array::f32(&[1, 4, 1, 4, 6], vec![0.0; 96]),
    );
    let with_cond = c.dir.join("state-with-cond.safetensors");
    write_arrays(&with_cond, &a, &Default::default()).unwrap();
    fails(
        &bundle_call(&c.bundle, &c.camera, &out, &["--state", p(&with_cond)]),
        &["state-with-cond.safetensors", "video.cond_latent", "VAE"],
    );
    // A state of the wrong width names the file and the tensor.
    let mut a = Arrays::new();
    a.insert("action.state".into(), Array::f32(&[1, 3], vec![0.0; 3]));
    let narrow = c.dir.join("state-narrow.safetensors");
    write_arrays(&narrow, &a, &Default::default()).unwrap();
    fails(
        &bundle_call(&c.bundle, &c.camera, &out, &["--state", p(&narrow)]),
        &["state-narrow.safetensors", "action.state"],
    );
    // --state without --bundle.
    fails(
        &[
            "infer",
            "--weights",
            p(&w),
            "--inputs",
            p(&c.state),
            "--state",
            p(&c.state),
            "--out",
            p(&out),
        ],
        &["--state", "--bundle"],
    );
    // No image, no prompt.
    fails(
        &[
            "infer",
            "--bundle",
            p(&c.bundle),
            "--prompt",
            PROMPT,
            "--out",
            p(&out),
        ],
        &["--image"],
    );
    fails(
        &[
            "infer",
            "--bundle",
            p(&c.bundle),
            "--image",
            p(&c.camera),
            "--out",
            p(&out),
        ],
        &["--prompt"],
    );
    assert!(!out.exists(), "no output after a failed command");
    // An existing --out is not replaced without --force.
    std::fs::write(&out, b"keep").unwrap();
    fails(
        &bundle_call(&c.bundle, &c.camera, &out, &[]),
        &["--out", "--force"],
    );
    assert_eq!(std::fs::read(&out).unwrap(), b"keep");
}

/// The library's [`ewam::pipeline::BundleEngine`]: the profile mode (VAE and
/// Qwen3-VL in their own timed submissions, the policy profiled) gives the
/// one submission's outputs bit for bit, and a split with every part.
#[test]
fn pipeline_profile_mode_gives_the_same_outputs() {
    use ewam::images::Rgb8;
    use ewam::models::ewam::call::CallOptions;
    use ewam::pipeline::{BundleEngine, BundleOptions, Observation};
    if common::ctx().is_none() {
        return;
    }
    let c = case("pipeline_profile");
    let ctx = ewam::Context::new().unwrap();
    let engine = BundleEngine::open(ctx, &c.bundle, false).unwrap();
    assert_eq!(engine.canvas(), (64, 96));
    let images = [
        Rgb8::from_file(&c.camera).unwrap(),
        Rgb8::from_file(&c.wrist).unwrap(),
    ];
    let arrays = read_arrays(&c.state).unwrap();
    let obs = Observation {
        images: &images,
        prompt: PROMPT,
        arrays: &arrays,
        label: "state.safetensors",
        seed: 7,
    };
    let call = CallOptions {
        steps: 3,
        ..Default::default()
    };
    let (one, t1) = engine
        .pipeline
        .call(&obs, &call, BundleOptions::default())
        .unwrap();
    let profiled = BundleOptions {
        profile: true,
        ..Default::default()
    };
    let (two, t2) = engine.pipeline.call(&obs, &call, profiled).unwrap();
    assert_eq!(one, two, "profile mode changed the outputs");
    assert!(t1.profile.is_none() && t1.call.gpu_ms > 0.0, "{t1:?}");
    let p = t2.profile.expect("a profile");
    eprintln!(
        "one submission {:.1} ms; profile ({:?} / {:?}): VAE {:.1} ms, Qwen3-VL {:.1} ms, \
         policy once {:.1} ms, steps {:?} ms, tail {:.1} ms",
        t1.call.gpu_ms,
        p.front_source,
        p.policy.source,
        p.vae_ms,
        p.vl_ms,
        p.policy.once_ms,
        p.policy.step_ms,
        p.policy.tail_ms
    );
    assert_eq!(p.policy.step_ms.len(), 3);
    assert!(p.vae_ms > 0.0 && p.vl_ms > 0.0 && p.policy.once_ms > 0.0);
    // No image: a named error, not a panic.
    let none = Observation { images: &[], ..obs };
    let e = engine
        .pipeline
        .call(&none, &call, BundleOptions::default())
        .unwrap_err();
    assert!(e.to_string().contains("--image"), "{e}");
}

/// clap's own consistency checks of the command line (`--bundle`'s
/// conflicts and `required_unless_present` name real arguments; clap runs
/// them only where debug assertions are on, so a plain `cargo test` build),
/// and how a bundle call and its conflicts parse.
#[test]
fn bundle_flags_parse() {
    use clap::{CommandFactory, Parser};
    ewam::commands::Cli::command().debug_assert();
    let argv = [
        "ewam", "infer", "--bundle", "B", "--image", "i.png", "--prompt", "p", "--out", "o",
    ];
    let cli = ewam::commands::Cli::try_parse_from(argv).unwrap();
    let ewam::commands::Command::Infer(a) = cli.command else {
        panic!("not infer");
    };
    assert!(a.call.weights.is_none() && a.call.inputs.is_none());
    assert_eq!(a.call.bundle.as_deref(), Some(Path::new("B")));
    // --inputs is no more optional without --bundle than before.
    let e = ewam::commands::Cli::try_parse_from(["ewam", "infer", "--weights", "w", "--out", "o"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("--inputs"), "{e}");
    let e = ewam::commands::Cli::try_parse_from([
        "ewam", "infer", "--bundle", "B", "--inputs", "i", "--out", "o",
    ])
    .unwrap_err()
    .to_string();
    assert!(e.contains("--bundle") && e.contains("--inputs"), "{e}");
}

/// `infer --bundle --future-png DIR` writes the frames `ewam vae decode`
/// makes of the outputs file's `video.future_latent`, byte for byte, and
/// refuses to replace them without `--force`.
#[test]
fn future_png_equals_vae_decode() {
    if common::ctx().is_none() {
        return;
    }
    let c = case("bundle_future_png");
    let (out, pngs, decoded) = (
        c.dir.join("out.safetensors"),
        c.dir.join("future"),
        c.dir.join("decoded"),
    );
    let call = bundle_call(&c.bundle, &c.camera, &out, &["--future-png", p(&pngs)]);
    let text = ok(&call);
    assert!(text.contains("predicted future frames"), "{text}");
    ok(&[
        "vae",
        "decode",
        "--vae",
        p(&c.bundle.join("vae")),
        "--latent",
        p(&out),
        "--out",
        p(&decoded),
    ]);
    // tiny: 2 future latent frames -> 1 + 4 frames of the 64 x 96 canvas
    for i in 0..5 {
        let name = format!("frame_{i:03}.png");
        let (a, b) = (pngs.join(&name), decoded.join(&name));
        let img = image::open(&a).unwrap_or_else(|e| panic!("{}: {e}", a.display()));
        assert_eq!((img.width(), img.height()), (96, 64), "{name}");
        assert_eq!(
            std::fs::read(&a).unwrap(),
            std::fs::read(&b).unwrap(),
            "{name}: infer --future-png vs vae decode"
        );
    }
    assert!(!pngs.join("frame_005.png").exists());
    let out2 = c.dir.join("out2.safetensors");
    let again = [&call[..7], &["--out", p(&out2)], &call[9..]].concat();
    fails(&again, &["--future-png", "frame_000.png", "--force"]);
    fails(
        &[
            "infer",
            "--weights",
            p(&c.bundle.join("ewam.safetensors")),
            "--inputs",
            p(&c.state),
            "--out",
            p(&c.dir.join("x.safetensors")),
            "--future-png",
            p(&c.dir.join("x")),
        ],
        &["--future-png", "only with --bundle"],
    );
}

/// `ewam bench --bundle DIR` prints the policy's report and then the front
/// end's parts, each with measured figures, and writes both into --json.
#[test]
fn bench_bundle_reports_the_front_end_parts() {
    if common::ctx().is_none() {
        return;
    }
    let c = case("bench_bundle");
    let json = c.dir.join("bench.json");
    let text = ok(&[
        "bench",
        "--bundle",
        p(&c.bundle),
        "--reps",
        "1",
        "--json",
        p(&json),
    ]);
    for needle in [
        "chunk ms",
        "bundle front end",
        "camera canvas 64 x 96",
        "VAE encode (one frame)",
        "Qwen3-VL",
        "whole call, one submission",
        "one profiled call",
        "predicted future decode (VAE decoder, once): 5 frames",
    ] {
        assert!(text.contains(needle), "no `{needle}` in:\n{text}");
    }
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let f = &v["front_end"];
    for part in ["vae_encode", "qwen3vl", "one_submission"] {
        let ms = f[part]["median_ms"].as_f64().unwrap();
        assert!(ms > 0.0 && ms.is_finite(), "{part}: {ms}");
    }
    assert!(f["vae_encode"]["flops"].as_f64().unwrap() > 0.0);
    assert_eq!(f["profiled"]["step_ms"].as_array().unwrap().len(), 5);
    assert!(v["policy"].is_object());
    fails(
        &["bench", "--bundle", p(&c.bundle), "--weights", p(&c.state)],
        &["--bundle"],
    );
    fails(
        &["bench", "--bundle", p(&c.bundle), "--preset", "tiny"],
        &["--preset"],
    );
    // The bundle's own files are inputs: never replaced, even with --force.
    let policy = c.bundle.join("ewam.safetensors");
    let before = std::fs::read(&policy).unwrap();
    fails(
        &[
            "bench",
            "--bundle",
            p(&c.bundle),
            "--json",
            p(&policy),
            "--force",
        ],
        &["--json", "ewam.safetensors"],
    );
    assert_eq!(std::fs::read(&policy).unwrap(), before);
}

/// Outputs that would land on a file the command reads are refused before
/// anything runs, `--force` or not: the bundle's VAE weights as `--out`, the
/// camera image among `--future-png`'s frames, a VAE file as `vae decode`'s
/// `--arrays`.
#[test]
fn outputs_never_replace_inputs() {
    let c = case("bundle_inputs_protected");
    let vae_weights = c.bundle.join("vae/diffusion_pytorch_model.safetensors");
    let before = std::fs::read(&vae_weights).unwrap();
    let base = [
        "infer",
        "--bundle",
        p(&c.bundle),
        "--prompt",
        PROMPT,
        "--force",
    ];
    fails(
        &[
            &base[..],
            &["--image", p(&c.camera), "--out", p(&vae_weights)],
        ]
        .concat(),
        &["--out", "diffusion_pytorch_model.safetensors"],
    );
    assert_eq!(std::fs::read(&vae_weights).unwrap(), before);
    let frames = c.dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let camera = frames.join("frame_000.png");
    std::fs::copy(&c.camera, &camera).unwrap();
    let out = c.dir.join("o.safetensors");
    fails(
        &[
            &base[..],
            &[
                "--image",
                p(&camera),
                "--out",
                p(&out),
                "--future-png",
                p(&frames),
            ],
        ]
        .concat(),
        &["--future-png", "frame_000.png"],
    );
    assert!(!out.exists());
    // tiny: z 4, latent 4 x 6
    let latent = c.dir.join("latent.safetensors");
    let mut a = Arrays::new();
    a.insert(
        "video.cond_latent".into(),
        Array::f32(&[1, 4, 1, 4, 6], vec![0.0; 96]),
    );
    write_arrays(&latent, &a, &Default::default()).unwrap();
    fails(
        &[
            "vae",
            "decode",
            "--vae",
            p(&c.bundle.join("vae")),
            "--latent",
            p(&latent),
            "--out",
            p(&c.dir.join("d")),
            "--arrays",
            p(&vae_weights),
            "--force",
        ],
        &["--arrays", "diffusion_pytorch_model.safetensors"],
    );
    assert_eq!(std::fs::read(&vae_weights).unwrap(), before);
}
