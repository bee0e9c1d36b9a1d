//! Hostile and careless inputs on the command line: every input path is
//! opened as a regular file only (a FIFO or a device is refused by name at
//! once, where it once hung or read without end), two outputs of one command
//! may not be the same file, a cut JPEG is refused rather than decoded into
//! other hidden states, a NaN in a front-end checkpoint is found by
//! `check-weights` and stops `ewam vl` before it writes, and each command
//! exits within a bound (a test that hangs fails, it does not wait).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::files::{join, scratch, split};
use common::qwen3vl::fixtures;
use serde_json::json;

/// Run `ewam ARGS` with `env` to its exit, killed (and failed) after 120 s:
/// (success, stdout and stderr).
fn bounded(args: &[&str], env: &[(&str, &Path)]) -> (bool, String) {
    let mut cmd = common::command(env!("CARGO_BIN_EXE_ewam"));
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            panic!("ewam {args:?} still running after 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

fn fails(args: &[&str], env: &[(&str, &Path)], needles: &[&str]) {
    let (ok, text) = bounded(args, env);
    assert!(!ok, "ewam {args:?} succeeded:\n{text}");
    for n in needles {
        assert!(text.contains(n), "ewam {args:?}: no {n:?} in\n{text}");
    }
}

/// `ewam vl --cpu --vl VL --image IMAGE --prompt hi --out OUT` fails with
/// `needles` and writes nothing.
fn vl_cpu_fails(vl: &Path, image: &Path, out: &Path, needles: &[&str]) {
    let args = [
        "vl",
        "--cpu",
        "--vl",
        s(vl),
        "--image",
        s(image),
        "--prompt",
        "hi",
    ];
    let mut all = args.to_vec();
    all.extend(["--out", s(out)]);
    fails(&all, &[], needles);
    assert!(!out.exists(), "{} written", out.display());
}

fn mkfifo(path: &Path) {
    let st = Command::new("mkfifo").arg(path).status().unwrap();
    assert!(st.success(), "mkfifo {}", path.display());
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Fixture `a`'s Qwen3-VL checkpoint copied into `dir` (tensors edited by
/// `edit`).
fn vl_copy(
    dir: &Path,
    edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>, &mut Vec<u8>),
) -> PathBuf {
    let src = &fixtures()[0];
    let vl = dir.join("vl");
    std::fs::create_dir_all(&vl).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, vl.join(p.file_name().unwrap())).unwrap();
    }
    let model = vl.join("model.safetensors");
    let (mut h, mut data) = split(&std::fs::read(&model).unwrap());
    edit(&mut h, &mut data);
    std::fs::write(&model, join(&h, &data)).unwrap();
    vl
}

#[test]
fn fifos_and_devices_are_refused_by_name_at_once() {
    let dir = scratch("inputs-fifo");
    let fifo = dir.join("pipe");
    mkfifo(&fifo);
    let vl = &fixtures()[0];
    let out = dir.join("out.safetensors");
    let vl_args = |image: &str| -> Vec<String> {
        [
            "vl",
            "--vl",
            s(vl),
            "--image",
            image,
            "--prompt",
            "hi",
            "--out",
            s(&out),
        ]
        .map(String::from)
        .to_vec()
    };
    let a = vl_args(s(&fifo));
    fails(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &[],
        &["pipe", "a FIFO, not a regular file"],
    );
    let a = vl_args("/dev/zero");
    fails(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        &[],
        &["/dev/zero", "a character device"],
    );
    fails(
        &["check-weights", s(&fifo)],
        &[],
        &["a FIFO, not a regular file"],
    );
    fails(
        &[
            "vae",
            "encode",
            "--vae",
            s(&common::wan_vae::case_dir("a")),
            "--image",
            s(&fifo),
            "--out",
            s(&out),
        ],
        &[],
        &["a FIFO"],
    );
    // The tuner's cache: once every command hung on a FIFO there.
    let cache = dir.join("cache");
    std::fs::create_dir_all(&cache).unwrap();
    mkfifo(&cache.join("tune.json"));
    let (_, text) = bounded(&["info"], &[("EWAM_CACHE", &cache)]);
    assert!(
        text.contains("tune.json") && text.contains("a FIFO"),
        "{text}"
    );
    assert!(!out.exists());
}

/// A cut JPEG through `ewam vl`: an error naming the file, not hidden
/// states of a grey-filled image; a cut PNG likewise.
#[test]
fn truncated_jpegs_are_refused() {
    let dir = scratch("inputs-jpeg");
    let img = image::RgbImage::from_fn(64, 48, |x, y| {
        image::Rgb([(x * 4) as u8, (y * 5) as u8, 90])
    });
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    let cut = dir.join("cut.jpg");
    // Cut just after the start-of-scan header: the decoder once filled the
    // rest with grey and `ewam vl` exited 0.
    let sos = bytes.windows(2).position(|p| p == [0xFF, 0xDA]).unwrap();
    let sos_len = u16::from_be_bytes([bytes[sos + 2], bytes[sos + 3]]) as usize;
    std::fs::write(&cut, &bytes[..sos + 2 + sos_len + 1]).unwrap();
    let out = dir.join("out.safetensors");
    let vl = &fixtures()[0];
    vl_cpu_fails(vl, &cut, &out, &["cut.jpg", "truncated JPEG"]);
    // A cut PNG: its decoder refuses it itself.
    let png = std::fs::read(vl.join("image0.png")).unwrap();
    let cut_png = dir.join("cut.png");
    std::fs::write(&cut_png, &png[..png.len() / 2]).unwrap();
    vl_cpu_fails(vl, &cut_png, &out, &["cut.png", "decoding the image"]);
}

/// A NaN in Qwen3-VL's final norm: `check-weights` on the directory names
/// the tensor, and `ewam vl --cpu` refuses to write non-finite hidden
/// states (it once wrote 960 of them with rc 0).
#[test]
fn non_finite_front_end_weights_and_outputs_are_named() {
    let dir = scratch("inputs-nan");
    let name = "model.language_model.norm.weight";
    let vl = vl_copy(&dir, |h, data| {
        let start = h[name]["data_offsets"][0].as_u64().unwrap() as usize;
        assert_eq!(h[name]["dtype"], json!("F32"), "fixture dtype");
        data[start..start + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    fails(
        &["check-weights", s(&vl)],
        &[],
        &[name, "NaN", "non-finite"],
    );
    let (ok, text) = bounded(&["check-weights", s(&fixtures()[0])], &[]);
    assert!(
        ok && text.contains("Qwen3-VL") && text.contains("tensors finite"),
        "{text}"
    );
    let (ok, text) = bounded(&["check-weights", s(&common::wan_vae::case_dir("a"))], &[]);
    assert!(ok && text.contains("Wan2.2 VAE"), "{text}");
    let png = dir.join("image.png");
    image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8, y as u8, 7]))
        .save(&png)
        .unwrap();
    let out = dir.join("out.safetensors");
    vl_cpu_fails(&vl, &png, &out, &["vl.hidden", "non-finite"]);
}

/// An image of an aspect ratio Qwen3-VL refuses: the error names the image
/// file and prints its size as width x height, as the other size errors do.
#[test]
fn image_size_errors_name_the_file() {
    let dir = scratch("inputs-thin");
    let thin = dir.join("thin.png");
    image::RgbImage::from_fn(500, 2, |x, _| image::Rgb([x as u8, 0, 0]))
        .save(&thin)
        .unwrap();
    let out = dir.join("out.safetensors");
    vl_cpu_fails(
        &fixtures()[0],
        &thin,
        &out,
        &["thin.png", "500 x 2 (width x height)", "aspect ratio"],
    );
}

/// A NaN in the front end of a pipeline call (`infer --vl`): the error names
/// the front end's `vl.hidden`, not only the policy's outputs it spoiled.
#[test]
fn a_non_finite_front_end_is_named_in_a_pipeline_call() {
    if common::ctx().is_none() {
        return;
    }
    use ewam::files::arrays::{write_arrays, Array, Arrays};
    let dir = scratch("inputs-nan-pipeline");
    let (w, vl) = (dir.join("w.safetensors"), dir.join("vl"));
    let (ok, text) = bounded(
        &[
            "init-weights",
            "--preset",
            "tiny",
            "--seed",
            "1",
            "--out",
            s(&w),
            "--vl-out",
            s(&vl),
        ],
        &[],
    );
    assert!(ok, "{text}");
    let model = vl.join("model.safetensors");
    let (h, mut data) = split(&std::fs::read(&model).unwrap());
    let name = "model.language_model.norm.weight";
    let start = h[name]["data_offsets"][0].as_u64().unwrap() as usize;
    let nan: &[u8] = match h[name]["dtype"].as_str().unwrap() {
        "F32" => &[0x00, 0x00, 0xc0, 0x7f],
        _ => &[0xc0, 0x7f],
    };
    data[start..start + nan.len()].copy_from_slice(nan);
    std::fs::write(&model, join(&h, &data)).unwrap();
    let cfg = ewam::models::ewam::WeightFile::open(&w)
        .unwrap()
        .config()
        .clone();
    let v = &cfg.video;
    let mut a = Arrays::new();
    let cond = vec![0.1; cfg.cond_latent_len()];
    let shape = [
        1,
        v.latent_channels,
        v.cond_frames,
        v.latent_height,
        v.latent_width,
    ];
    a.insert("video.cond_latent".into(), Array::f32(&shape, cond));
    let state = vec![0.0; cfg.action.state_dim];
    a.insert(
        "action.state".into(),
        Array::f32(&[1, cfg.action.state_dim], state),
    );
    let inputs = dir.join("inputs.safetensors");
    write_arrays(&inputs, &a, &Default::default()).unwrap();
    let png = dir.join("image.png");
    image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8, y as u8, 7]))
        .save(&png)
        .unwrap();
    let out = dir.join("out.safetensors");
    let args = [
        "infer",
        "--weights",
        s(&w),
        "--inputs",
        s(&inputs),
        "--vl",
        s(&vl),
        "--image",
        s(&png),
        "--prompt",
        "hi",
        "--steps",
        "1",
        "--out",
        s(&out),
    ];
    fails(&args, &[], &["vl.hidden", "Qwen3-VL", "non-finite"]);
    assert!(!out.exists());
}
