//! The subtask decoder (SPEC section 12) around its fixture: the outputs
//! themselves are checked against `tiny-subtask` in `tests/model_gpu.rs`
//! (f32 and f16) and `tests/model_reference.rs` (CPU). Here: the decoding
//! loop adds no submission however many tokens it generates, a shorter
//! `max_tokens` gives the prefix of the longer run, and bad decoder configs
//! are errors naming the field (the CLI writing nothing); a post-trained
//! bundle (`init-weights --subtask --bundle-out`, its decoder reading the
//! Qwen3-VL checkpoint's embedding) prints the subtask with `ewam infer
//! --bundle` and answers openpi's own client with `subtask` text.

mod common;

use ewam::files::arrays::read_arrays;
use ewam::models::ewam::call::CallOptions;
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::{Engine, WeightFile};
use serde_json::Value;

use common::files;
use common::serve::{openpi_client_check, openpi_python, runtime, Client, Obs, ServerProcess};

/// The tiny-subtask model with its `ewam.config`'s `subtask` edited.
fn edited_model(
    dir: &std::path::Path,
    name: &str,
    edit: impl FnOnce(&mut Value),
) -> std::path::PathBuf {
    files::edited("tiny-subtask", "model", dir, name, |header, _| {
        let meta = header["__metadata__"].as_object_mut().unwrap();
        let mut cfg: Value = serde_json::from_str(meta["ewam.config"].as_str().unwrap()).unwrap();
        edit(&mut cfg["subtask"]);
        meta.insert("ewam.config".into(), Value::String(cfg.to_string()));
    })
}

/// Submissions of one call (outputs read back included) and its tokens.
fn call(weights: &std::path::Path) -> (u64, Vec<i32>, Vec<i32>) {
    let ctx = ewam::Context::new().unwrap();
    let file = WeightFile::open(weights).unwrap();
    let engine = Engine::new(ctx, &file, false).unwrap();
    let inputs = Inputs::read(&files::fixture("tiny-subtask", "inputs"), file.config(), 0).unwrap();
    let opts = CallOptions {
        steps: 5,
        ..Default::default()
    };
    // A first call builds the plan (its uploads and pipelines are not the call's).
    engine.run(&inputs, &opts).unwrap();
    let before = engine.ctx.submissions();
    let out = engine.run(&inputs, &opts).unwrap();
    let n = engine.ctx.submissions() - before;
    let s = out.subtask.expect("the decoder's outputs");
    (n, s.tokens, s.length)
}

#[test]
fn decoding_adds_no_submission_per_token() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("subtask_submissions");
    let full = files::fixture("tiny-subtask", "model");
    let short = edited_model(&dir, "short.safetensors", |s| s["max_tokens"] = 3.into());
    let (n12, tokens12, len12) = call(&full);
    let (n3, tokens3, len3) = call(&short);
    eprintln!("submissions per call: {n12} with max_tokens 12 ({len12:?} generated), {n3} with 3");
    assert_eq!(n12, n3, "the decoder's token count changed the submissions");
    assert!(n12 < 12, "{n12} submissions for a call of 5 steps");
    let want = read_arrays(&files::fixture("tiny-subtask", "expected")).unwrap();
    assert_eq!(tokens12, want["subtask.tokens"].as_i32().unwrap());
    // max_tokens 3: the first three ids of each sample, lengths capped at 3.
    for b in 0..2 {
        assert_eq!(
            tokens3[b * 3..b * 3 + 3],
            tokens12[b * 12..b * 12 + 3],
            "sample {b}"
        );
        assert_eq!(len3[b], len12[b].min(3), "sample {b}");
    }
}

/// An edit of the `subtask` config object.
type Edit = fn(&mut Value);

#[test]
fn bad_decoder_configs_are_named_errors() {
    let dir = files::scratch("subtask_bad");
    let cases: [(&str, Edit, &str); 6] = [
        ("kv_heads", |s| s["kv_heads"] = 3.into(), "subtask.kv_heads"),
        (
            "start",
            |s| s["start_token"] = 64.into(),
            "subtask.start_token",
        ),
        (
            "end",
            |s| s["end_tokens"] = serde_json::json!([2, 640]),
            "subtask.end_tokens",
        ),
        ("zero", |s| s["max_tokens"] = 0.into(), "subtask.max_tokens"),
        (
            "huge",
            |s| s["max_tokens"] = 5000.into(),
            "subtask.max_tokens",
        ),
        ("odd", |s| s["head_dim"] = 15.into(), "subtask.head_dim"),
    ];
    for (name, edit, field) in cases {
        let model = edited_model(&dir, &format!("{name}.safetensors"), edit);
        let e = WeightFile::open(&model).unwrap_err().to_string();
        assert!(e.contains(field), "{name}: {e}");
        let out = dir.join(format!("{name}.out.safetensors"));
        let st = common::command(env!("CARGO_BIN_EXE_ewam"))
            .args(["infer", "--cpu", "--weights"])
            .arg(&model)
            .arg("--inputs")
            .arg(files::fixture("tiny-subtask", "inputs"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(!st.status.success() && err.contains(field), "{name}: {err}");
        assert!(!out.exists(), "{name}: wrote {}", out.display());
    }
}

/// `ewam serve` on a post-trained model answers with `subtask_tokens`, the
/// ids the engine generates for the same observation up to the end (no
/// tokenizer without `--vl`/`--bundle`, so no `subtask` text).
#[test]
fn served_replies_carry_the_subtask_tokens() {
    if common::ctx().is_none() {
        return;
    }
    let model = files::fixture("tiny-subtask", "model");
    let file = WeightFile::open(&model).unwrap();
    let cfg = file.config().clone();
    // Both at f32 (the server's default is f16 on matrix units).
    let ctx = ewam::Context::new()
        .and_then(|c| c.with_precision(ewam::kernels::Precision::F32))
        .unwrap();
    let engine = Engine::new(ctx, &file, false).unwrap();
    let mut server = ServerProcess::start(
        env!("CARGO_BIN_EXE_ewam"),
        &model,
        &[
            "--steps",
            "5",
            "--max-batch",
            "1",
            "--vl-tokens",
            "8",
            "--precision",
            "f32",
        ],
    );
    let rt = runtime();
    rt.block_on(async {
        let mut c = Client::connect(server.addr).await;
        for (i, n) in [8usize, 3, 5].into_iter().enumerate() {
            let obs = Obs::random(&cfg, n, 300 + i as u64, i);
            let reply = c.infer(obs.to_msg(&cfg)).await.unwrap();
            let opts = CallOptions {
                steps: 5,
                ..Default::default()
            };
            let out = engine.run(&obs.to_inputs(&cfg), &opts).unwrap();
            let s = out.subtask.unwrap();
            let want = s.tokens[..s.length[0] as usize].to_vec();
            assert_eq!(
                reply.subtask_tokens.as_deref(),
                Some(&want[..]),
                "observation {i}"
            );
            assert_eq!(reply.subtask, None);
            assert_eq!(reply.actions, out.action, "observation {i}: actions");
        }
    });
    let (status, log) = server.terminate();
    assert!(status.success() || status.code().is_none(), "{log}");
}

/// A PNG of `ewam::images::camera_image(h, w)`.
fn write_camera(path: &std::path::Path, h: usize, w: usize) -> Vec<u8> {
    let img = ewam::images::camera_image(h, w).unwrap();
    let f = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .unwrap()
        .write_image_data(&img.data)
        .unwrap();
    img.data
}

#[test]
fn a_post_trained_bundle_answers_openpi_clients_with_subtask_text() {
    if common::ctx().is_none() {
        return;
    }
    let Some(python) = openpi_python() else {
        return;
    };
    let dir = files::scratch("subtask_bundle");
    let bundle = dir.join("bundle");
    let exe = env!("CARGO_BIN_EXE_ewam");
    let run = |args: &[&str]| {
        let o = common::cli::run_ok(common::command(exe).args(args));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let b = bundle.to_str().unwrap();
    run(&[
        "init-weights",
        "--preset",
        "tiny",
        "--seed",
        "9",
        "--subtask",
        "--bundle-out",
        b,
    ]);
    let cfg = WeightFile::open(bundle.join("ewam.safetensors"))
        .unwrap()
        .config()
        .clone();
    assert!(cfg.subtask.is_some());
    let (h, w) = (16 * cfg.video.latent_height, 16 * cfg.video.latent_width);
    let cam = dir.join("camera.png");
    let pixels = write_camera(&cam, h, w);
    let prompt = "stack the red block on the blue one";
    let out = dir.join("out.safetensors");
    let printed = run(&[
        "infer",
        "--bundle",
        b,
        "--image",
        cam.to_str().unwrap(),
        "--prompt",
        prompt,
        "--seed",
        "7",
        "--out",
        out.to_str().unwrap(),
    ]);
    let arrays = read_arrays(&out).unwrap();
    let (tokens, len) = (
        arrays["subtask.tokens"].as_i32().unwrap().to_vec(),
        arrays["subtask.length"].as_i32().unwrap()[0] as usize,
    );
    let ids: Vec<u32> = tokens[..len].iter().map(|&t| t as u32).collect();
    let tok = ewam::models::qwen3vl::prompt::Tokenizer::from_file(bundle.join("vl/tokenizer.json"))
        .unwrap();
    let text = tok.decode(&ids).unwrap();
    assert!(
        printed.contains(&format!("subtask[0]: {text:?} ({len} ids)")),
        "{printed}"
    );

    let mut server =
        ServerProcess::start_bundle(exe, &bundle, &["--steps", "5", "--max-batch", "1"]);
    let obs = serde_json::json!({
        "observation/image": {"dtype": "|u1", "shape": [h, w, 3], "hex": hex(&pixels)},
        "prompt": {"str": prompt},
        "seed": {"npgeneric": "<i8", "value": 7},
    });
    let cases = serde_json::json!({"good": [obs], "bad": []});
    let res = openpi_client_check(&python, &server, &cases, &dir);
    let (status, log) = server.terminate();
    assert!(status.success() || status.code().is_none(), "{log}");
    let reply = &res["good"][0];
    let served: Vec<u32> = reply["subtask_tokens"]
        .as_array()
        .unwrap_or_else(|| panic!("no subtask_tokens in {reply}"))
        .iter()
        .map(|t| t.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(served, ids, "served ids against `ewam infer --bundle`");
    assert_eq!(reply["subtask"].as_str(), Some(text.as_str()), "{reply}");
    eprintln!("served subtask: {text:?} ({} ids)", served.len());
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `ewam bench` on a post-trained model reports the decoder apart: the
/// tail's time per token, FLOPs per token from the config and the head's
/// bytes, in the text and the JSON (`subtask` is null without a decoder).
#[test]
fn bench_reports_the_decoder_apart() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("subtask_bench");
    let json = dir.join("bench.json");
    let model = files::fixture("tiny-subtask", "model");
    let o = common::cli::run_ok(
        common::command(env!("CARGO_BIN_EXE_ewam"))
            .args(["--precision", "f32", "bench", "--weights"])
            .arg(&model)
            .args(["--reps", "1", "--vl-tokens", "9", "--batch", "2", "--json"])
            .arg(&json),
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("subtask decoder, batch 2 steps 5: tail"),
        "{out}"
    );
    assert!(out.contains("12 greedy tokens"), "{out}");
    let j: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let r = &j["results"][0];
    let d = &r["subtask"];
    assert_eq!(d["tokens"], 12, "{d}");
    let cfg = WeightFile::open(&model).unwrap().config().clone();
    let c = cfg.subtask.as_ref().unwrap();
    let want = 2.0 * ewam::models::ewam::subtask::flops_per_token(c, cfg.vl.dim, 64);
    assert_eq!(d["flops_per_token"].as_f64(), Some(want), "{d}");
    assert_eq!(d["head_bytes"], 64 * 40 * 4, "{d}");
    let tail = r["tail_ms"]["min"].as_f64().unwrap();
    assert!(tail > 0.0, "{r}");
    let per = d["ms_per_token"].as_f64().unwrap();
    assert!((per * 12.0 - tail).abs() < 1e-9 * tail.max(1.0), "{d}");
}
