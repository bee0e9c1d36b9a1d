//! The front-end commands end to end on a random `tiny` bundle from
//! `ewam init-weights --vl-out`: `ewam infer --vl` (Qwen3-VL and the policy
//! in one submission) gives the actions of `ewam vl` followed by
//! `ewam infer` on those hidden states (to 1e-6); `ewam vl --cpu` agrees
//! with the GPU (rel-L2 1e-4); flag and bundle mistakes are named errors.

mod common;

use std::path::{Path, PathBuf};

use common::cli::{ewam, ok, p};
use ewam::files::arrays::{read_arrays, write_arrays, Arrays};
use ewam::kernels::tolerance::rel_l2;

/// A smooth synthetic RGB picture, `h x w`, as PNG.
fn write_png(path: &Path, w: u32, h: u32) {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.push((x * 255 / w.max(1)) as u8);
            data.push((y * 255 / h.max(1)) as u8);
            data.push(((x + y) * 97 % 256) as u8);
        }
    }
    let f = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(&data).unwrap();
}

struct Bundle {
    dir: PathBuf,
    weights: PathBuf,
    vl: PathBuf,
    image: PathBuf,
    /// Inputs without `vl.*`.
    inputs: PathBuf,
}

impl Bundle {
    /// `--vl DIR --image IMAGE --prompt P` on this bundle's Qwen3-VL
    /// directory.
    fn front<'a>(&'a self, image: &'a Path) -> [&'a str; 6] {
        ["--vl", p(&self.vl), "--image", p(image), "--prompt", PROMPT]
    }

    /// `ewam vl --vl DIR --image IMAGE --prompt P --out O`.
    fn vl(&self, image: &Path, out: &Path) -> (bool, String) {
        ewam(&[&["vl"][..], &self.front(image), &["--out", p(out)]].concat())
    }

    /// `ewam infer --weights W --inputs I --vl DIR --image IMG --prompt P
    /// --out O` with this bundle's image.
    fn infer_vl(&self, weights: &Path, inputs: &Path, out: &Path) -> (bool, String) {
        let files = ["infer", "--weights", p(weights), "--inputs", p(inputs)];
        let out = ["--out", p(out)];
        ewam(&[&files[..], &self.front(&self.image), &out].concat())
    }
}

fn bundle(test: &str) -> Bundle {
    let dir = common::files::scratch(test);
    let (weights, vl) = (dir.join("policy.safetensors"), dir.join("vl"));
    ok(&[
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "3",
        "--out",
        p(&weights),
        "--vl-out",
        p(&vl),
    ]);
    let full = dir.join("full.safetensors");
    ok(&[
        "init-inputs",
        "--weights",
        p(&weights),
        "--out",
        p(&full),
        "--vl-tokens",
        "8",
    ]);
    let mut arrays = read_arrays(&full).unwrap();
    arrays.retain(|k, _| !k.starts_with("vl."));
    let inputs = dir.join("inputs.safetensors");
    write_arrays(&inputs, &arrays, &Default::default()).unwrap();
    let image = dir.join("camera.png");
    write_png(&image, 96, 64);
    Bundle {
        dir,
        weights,
        vl,
        image,
        inputs,
    }
}

const PROMPT: &str = "pick up the red block";

fn f32s(a: &Arrays, name: &str) -> Vec<f32> {
    a[name]
        .as_f32()
        .unwrap_or_else(|| panic!("{name} is not f32"))
        .to_vec()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .fold(0.0, f64::max)
}

#[test]
fn infer_with_vl_equals_vl_then_infer() {
    if common::ctx().is_none() {
        return;
    }
    let b = bundle("infer_with_vl");
    let vl_out = b.dir.join("vl.safetensors");
    let (success, text) = b.vl(&b.image, &vl_out);
    assert!(success, "ewam vl failed:\n{text}");
    // The inputs plus vl.hidden and vl.image_mask from `ewam vl`.
    let vl = read_arrays(&vl_out).unwrap();
    let mut with_vl = read_arrays(&b.inputs).unwrap();
    for k in ["vl.hidden", "vl.image_mask"] {
        with_vl.insert(k.into(), vl[k].clone());
    }
    let inputs2 = b.dir.join("inputs-with-vl.safetensors");
    write_arrays(&inputs2, &with_vl, &Default::default()).unwrap();
    let (o1, o2) = (b.dir.join("o1.safetensors"), b.dir.join("o2.safetensors"));
    ok(&[
        "infer",
        "--weights",
        p(&b.weights),
        "--inputs",
        p(&inputs2),
        "--out",
        p(&o1),
    ]);
    let (success, text) = b.infer_vl(&b.weights, &b.inputs, &o2);
    assert!(success, "ewam infer --vl failed:\n{text}");
    let (a1, a2) = (read_arrays(&o1).unwrap(), read_arrays(&o2).unwrap());
    for name in ["action", "video.future_latent"] {
        let e = max_abs(&f32s(&a1, name), &f32s(&a2, name));
        eprintln!("{name}: max |infer --vl - (vl + infer)| = {e:.3e}");
        assert!(e <= 1e-6, "{name}: {e:e} > 1e-6");
    }
}

#[test]
fn vl_gpu_matches_cpu_reference() {
    if common::ctx().is_none() {
        return;
    }
    let b = bundle("vl_gpu_cpu");
    let with_image = [&["vl"][..], &b.front(&b.image)].concat();
    // A text-only prompt runs no vision tower.
    let text_only = ["vl", "--vl", p(&b.vl), "--prompt", PROMPT];
    for (case, base) in [("image", &with_image[..]), ("text", &text_only[..])] {
        let g = b.dir.join(format!("gpu-{case}.safetensors"));
        let c = b.dir.join(format!("cpu-{case}.safetensors"));
        ok(&[base, &["--out", p(&g)]].concat());
        ok(&[base, &["--out", p(&c), "--cpu"]].concat());
        compare_gpu_cpu(case, &g, &c);
    }
}

fn compare_gpu_cpu(case: &str, g: &Path, c: &Path) {
    let (ag, ac) = (read_arrays(g).unwrap(), read_arrays(c).unwrap());
    assert_eq!(ag["vl.tokens"].data, ac["vl.tokens"].data, "token ids");
    assert_eq!(
        ag["vl.image_mask"].data, ac["vl.image_mask"].data,
        "image mask"
    );
    let (hg, hc) = (f32s(&ag, "vl.hidden"), f32s(&ac, "vl.hidden"));
    let rel = rel_l2(&hg, &hc);
    eprintln!("{case}: vl.hidden GPU vs CPU reference: rel-L2 {rel:.3e}");
    assert!(rel <= 1e-4, "rel-L2 {rel:e}");
}

#[test]
fn front_end_mistakes_are_named() {
    let b = bundle("front_mistakes");
    let out = b.dir.join("o.safetensors");
    // --image without --vl.
    let (success, text) = ewam(&[
        "infer",
        "--weights",
        p(&b.weights),
        "--inputs",
        p(&b.inputs),
        "--image",
        p(&b.image),
        "--out",
        p(&out),
    ]);
    assert!(!success && text.contains("--vl"), "{text}");
    // vl.* in the inputs together with --vl.
    let full = b.dir.join("full.safetensors");
    let (success, text) = b.infer_vl(&b.weights, &full, &out);
    assert!(
        !success && text.contains("vl.hidden") && text.contains("front end"),
        "{text}"
    );
    // A policy whose VL stream does not fit the checkpoint: names both sides.
    let small = b.dir.join("small.safetensors");
    ok(&[
        "init-weights",
        "--preset",
        "small",
        "--seed",
        "1",
        "--out",
        p(&small),
    ]);
    let (success, text) = b.infer_vl(&small, &b.inputs, &out);
    assert!(
        !success && text.contains("vl.dim") && text.contains("hidden_size"),
        "{text}"
    );
    // A missing image file is named.
    let (success, text) = b.vl(&b.dir.join("nope.png"), &out);
    assert!(!success && text.contains("nope.png"), "{text}");
    assert!(!out.exists(), "no output after a failed command");
}

/// `ewam vl` on fixture `b` (two images, sharded checkpoint) against
/// transformers: token ids exactly, every hidden layer within rel-L2 1e-4.
#[test]
fn vl_command_matches_transformers_fixture() {
    if common::ctx().is_none() {
        return;
    }
    let fx = common::qwen3vl::fixture_dir("b");
    let prompt = std::fs::read_to_string(fx.join("prompt.txt")).unwrap();
    let out = common::files::scratch("vl_command_fixture").join("vl.safetensors");
    ok(&[
        "vl",
        "--vl",
        p(&fx),
        "--image",
        p(&fx.join("image0.png")),
        "--image",
        p(&fx.join("image1.png")),
        "--prompt",
        prompt.trim_end_matches('\n'),
        "--out",
        p(&out),
    ]);
    let got = read_arrays(&out).unwrap();
    let want = read_arrays(&fx.join("expected.safetensors")).unwrap();
    assert_eq!(got["vl.tokens"].data, want["vl.tokens"].data, "token ids");
    assert_eq!(
        got["vl.image_mask"].data, want["vl.image_mask"].data,
        "image mask"
    );
    let (g, w) = (f32s(&got, "vl.hidden"), f32s(&want, "vl.hidden"));
    let shape = &want["vl.hidden"].shape;
    let per = shape[2] * shape[3];
    for l in 0..shape[1] {
        let (a, b) = (&g[l * per..(l + 1) * per], &w[l * per..(l + 1) * per]);
        let rel = rel_l2(a, b);
        eprintln!("ewam vl, fixture b, layer {l}: rel-L2 {rel:.3e}");
        assert!(rel <= 1e-4, "layer {l}: rel-L2 {rel:e}");
    }
}

/// `ewam bench-vl` on a checkpoint: its JSON holds the call's figures
/// (the values are measurements; only their presence and sanity are checked).
#[test]
fn bench_vl_reports_the_front_end() {
    if common::ctx().is_none() {
        return;
    }
    let b = bundle("bench_vl");
    let json = b.dir.join("bench.json");
    let text = ok(&[
        "bench-vl",
        "--vl",
        p(&b.vl),
        "--height",
        "64",
        "--width",
        "96",
        "--reps",
        "1",
        "--json",
        p(&json),
    ]);
    assert!(text.contains("GFLOP"), "{text}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["patches"], 24, "64 x 96 at patch 16: 4 x 6 patches");
    assert_eq!(v["image_tokens"], 6);
    assert!(v["flops"].as_f64().unwrap() > 0.0 && v["dispatches"].as_u64().unwrap() > 0);
    assert!(v["median_ms"].as_f64().unwrap() >= v["min_ms"].as_f64().unwrap());
}
