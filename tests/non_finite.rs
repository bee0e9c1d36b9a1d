//! Non-finite results are errors, never success: a NaN weight or finite
//! inputs of +-3e38 make `ewam infer` fail naming the output (and, with
//! `--check-activations`, the first block that went non-finite), and
//! `Engine::run` return `Error::NonFinite`; `ewam check-weights` lists the
//! tensor; the server answers a non-finite request with an error frame and
//! the finite request of the same batch with its actions.
//!
//! Model: the `tiny-isolated` fixture.

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use ewam::models::ewam::call::CallOptions;
use ewam::models::ewam::io::Inputs;
use ewam::models::ewam::WeightFile;
use ewam::{Engine, Error, PlanOptions};
use serde_json::{Map, Value};

use common::files::{self, tiny_weights};
use common::serve::{Client, Obs, ServerProcess};

/// The tensor the tests poison.
const NAN_TENSOR: &str = "action.blocks.0.ffn.0.weight";

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

/// Overwrite f32 element `i` of tensor `name` in a safetensors file's data.
fn set_f32(header: &Map<String, Value>, data: &mut [u8], name: &str, i: usize, v: f32) {
    let t = &header[name];
    assert_eq!(t["dtype"], "F32", "{name}");
    let start = t["data_offsets"][0].as_u64().unwrap() as usize + 4 * i;
    data[start..start + 4].copy_from_slice(&v.to_le_bytes());
}

/// The fixture's weights with one NaN in [`NAN_TENSOR`].
fn nan_weights(dir: &Path) -> PathBuf {
    files::edited("tiny-isolated", "model", dir, "nan.safetensors", |h, d| {
        set_f32(h, d, NAN_TENSOR, 3, f32::NAN)
    })
}

/// The fixture's inputs with `video.cond_latent` at +-3e38 (finite, but
/// every sum over it overflows).
fn huge_inputs(dir: &Path) -> PathBuf {
    files::edited(
        "tiny-isolated",
        "inputs",
        dir,
        "huge.safetensors",
        |h, d| {
            let n: u64 = h["video.cond_latent"]["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .product();
            for i in 0..n as usize {
                let v = if i % 2 == 0 { 3e38 } else { -3e38 };
                set_f32(h, d, "video.cond_latent", i, v);
            }
        },
    )
}

fn run(args: &[&std::ffi::OsStr]) -> Output {
    common::command(exe()).args(args).output().unwrap()
}

fn infer(weights: &Path, inputs: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut a: Vec<&std::ffi::OsStr> = vec![
        "infer".as_ref(),
        "--weights".as_ref(),
        weights.as_os_str(),
        "--inputs".as_ref(),
        inputs.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--steps".as_ref(),
        "2".as_ref(),
    ];
    a.extend(extra.iter().map(std::ffi::OsStr::new));
    run(&a)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `ewam infer` fails, names the outputs, writes nothing.
fn assert_infer_fails(weights: &Path, inputs: &Path, dir: &Path, extra: &[&str]) -> String {
    let out = dir.join(format!("out{}.safetensors", extra.len()));
    let o = infer(weights, inputs, &out, extra);
    let e = stderr(&o);
    assert!(!o.status.success(), "infer succeeded: {e}");
    assert!(
        e.contains("non-finite result") && e.contains("`action`"),
        "{e}"
    );
    // The fixture's inputs hold two samples; both went bad.
    assert!(
        e.contains("sample 0 of 2") && e.contains("sample 1 of 2"),
        "{e}"
    );
    assert!(!out.exists(), "an outputs file was written");
    e
}

#[test]
fn infer_fails_naming_the_output_on_a_nan_weight() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("nonfinite-infer-weight");
    let w = nan_weights(&dir);
    let inputs = files::fixture("tiny-isolated", "inputs");
    let e = assert_infer_fails(&w, &inputs, &dir, &[]);
    assert!(e.contains("--check-activations"), "{e}");
    // The debug flag names where it started: block 0's action FFN.
    let e = assert_infer_fails(&w, &inputs, &dir, &["--check-activations"]);
    assert!(
        e.contains("step 0, block 0, action stream") && e.contains("`action.blocks.0`"),
        "{e}"
    );
    // The same with the environment switch.
    let out = dir.join("env.safetensors");
    let o = common::command(exe())
        .env("EWAM_CHECK_ACTIVATIONS", "1")
        .args(["infer", "--steps", "2", "--weights"])
        .arg(&w)
        .arg("--inputs")
        .arg(&inputs)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("step 0, block 0, action stream"),
        "{}",
        stderr(&o)
    );
    // The healthy model still writes its outputs.
    let good = dir.join("good.safetensors");
    let o = infer(&tiny_weights(), &inputs, &good, &["--check-activations"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(good.exists());
}

#[test]
fn infer_fails_on_huge_finite_inputs() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("nonfinite-infer-inputs");
    let inputs = huge_inputs(&dir);
    let e = assert_infer_fails(&tiny_weights(), &inputs, &dir, &["--check-activations"]);
    assert!(e.contains("video.future_latent"), "{e}");
    // The condition frame reaches the streams through block 0's attention.
    assert!(
        e.contains("first non-finite activations: step 0, block 0"),
        "{e}"
    );
}

#[test]
fn engine_run_returns_non_finite_per_sample() {
    if common::ctx().is_none() {
        return;
    }
    let dir = files::scratch("nonfinite-engine");
    let file = WeightFile::open(nan_weights(&dir)).unwrap();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let cfg = file.config().clone();
    let one = Inputs::read(&files::fixture("tiny-isolated", "inputs"), &cfg, 0).unwrap();
    let call = CallOptions {
        steps: 2,
        ..Default::default()
    };
    match engine.run(&one, &call) {
        Err(Error::NonFinite {
            outputs,
            samples,
            message,
        }) => {
            assert!(outputs.contains(&"action".to_string()), "{outputs:?}");
            assert_eq!(samples, [0, 1]);
            assert!(
                message.contains("`action` holds 256 NaN/Inf of 256"),
                "{message}"
            );
        }
        other => panic!("expected Error::NonFinite, got {other:?}"),
    }
    let debug = PlanOptions {
        check_activations: true,
        ..Default::default()
    };
    let e = engine.run_with(&one, &call, debug).unwrap_err().to_string();
    assert!(e.contains("step 0, block 0, action stream"), "{e}");
}

#[test]
fn huge_inputs_fail_only_their_sample() {
    if common::ctx().is_none() {
        return;
    }
    let file = WeightFile::open(tiny_weights()).unwrap();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let cfg = file.config().clone();
    // Two samples; sample 1's condition frame at +-3e38.
    let good = Inputs::read(&files::fixture("tiny-isolated", "inputs"), &cfg, 0).unwrap();
    assert_eq!(good.batch, 2);
    let mut batch = good.clone();
    let half = batch.cond_latent.len() / 2;
    for (i, v) in batch.cond_latent[half..].iter_mut().enumerate() {
        *v = if i % 2 == 0 { 3e38 } else { -3e38 };
    }
    let call = CallOptions {
        steps: 2,
        ..Default::default()
    };
    let (out, _, checks) = engine
        .run_each(&batch, &call, PlanOptions::default())
        .unwrap();
    assert!(checks[0].is_ok(), "{checks:?}");
    let e = checks[1].as_ref().unwrap_err().to_string();
    assert!(e.contains("sample 1 of 2") && e.contains("`action`"), "{e}");
    // The finite sample is exactly what it gets beside a finite neighbour.
    let clean = engine.run(&good, &call).unwrap();
    let per = cfg.chunk_len();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&out.action[..per]), bits(&clean.action[..per]));
    // Engine::run on the batch: one error naming the bad sample only.
    match engine.run(&batch, &call) {
        Err(Error::NonFinite { samples, .. }) => assert_eq!(samples, [1]),
        other => panic!("expected Error::NonFinite, got {other:?}"),
    }
}

#[test]
fn debug_checks_cost_nothing_by_default() {
    if common::ctx().is_none() {
        return;
    }
    let file = WeightFile::open(tiny_weights()).unwrap();
    let engine = Engine::new(ewam::Context::new().unwrap(), &file, false).unwrap();
    let shape = ewam::PlanShape {
        batch: 1,
        vl_tokens: 8,
        text_len: 0,
        max_steps: 4,
    };
    let plain = engine.build_plan(shape, PlanOptions::default()).unwrap();
    let debug = PlanOptions {
        check_activations: true,
        ..Default::default()
    };
    let checked = engine.build_plan(shape, debug).unwrap();
    let (o, s, t) = plain.dispatch_counts();
    let (o2, s2, t2) = checked.dispatch_counts();
    let layers = file.config().layers;
    assert_eq!((o2, s2, t2), (o, s + 2 * layers, t), "two checks per block");
    // The tail: phase head (mean, 2 GEMMs) and the three output checks.
    assert_eq!(t, 3 + 3);
}

#[test]
fn check_weights_lists_the_tensor() {
    let dir = files::scratch("nonfinite-check-weights");
    let w = nan_weights(&dir);
    let o = run(&["check-weights".as_ref(), w.as_os_str()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(1), "{out}{}", stderr(&o));
    assert!(
        out.contains(&format!("tensor `{NAN_TENSOR}`"))
            && out.contains("1 non-finite of")
            && out.contains("first at flat index 3 (NaN)"),
        "{out}"
    );
    assert_eq!(out.lines().count(), 1, "only the poisoned tensor: {out}");
    let e = stderr(&o);
    assert!(e.contains("1 of") && e.contains(NAN_TENSOR), "{e}");
    let o = run(&["check-weights".as_ref(), tiny_weights().as_os_str()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("tensors finite"));
    // --check-weights refuses before any device work.
    let out = dir.join("o.safetensors");
    let inputs = files::fixture("tiny-isolated", "inputs");
    let o = infer(&w, &inputs, &out, &["--check-weights"]);
    assert!(
        !o.status.success() && stderr(&o).contains(NAN_TENSOR),
        "{}",
        stderr(&o)
    );
    assert!(!stderr(&o).contains("non-finite result"), "{}", stderr(&o));
}

#[test]
fn server_answers_a_non_finite_request_with_an_error_frame() {
    if common::ctx().is_none() {
        return;
    }
    let mut server = ServerProcess::start(
        exe(),
        &tiny_weights(),
        &[
            "--steps",
            "2",
            "--max-batch",
            "2",
            "--batch-window-ms",
            "1000",
            "--vl-tokens",
            "16",
        ],
    );
    let cfg = WeightFile::open(tiny_weights()).unwrap().config().clone();
    let good = Obs::random(&cfg, 9, 5, 0);
    let mut bad = Obs::random(&cfg, 7, 6, 1);
    for (i, v) in bad.cond.iter_mut().enumerate() {
        *v = if i % 2 == 0 { 3e38 } else { -3e38 };
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (g, b) = rt.block_on(async {
        let (mut cg, mut cb) = (
            Client::connect(server.addr).await,
            Client::connect(server.addr).await,
        );
        let (mg, mb) = (good.to_msg(&cfg), bad.to_msg(&cfg));
        tokio::join!(cg.infer(mg), cb.infer(mb))
    });
    let g = g.expect("the finite request gets its actions");
    assert_eq!(g.batch_size, 2, "both requests ran as one call");
    assert!(g.actions.iter().all(|v| v.is_finite()));
    let engine = Engine::new(
        ewam::Context::new().unwrap(),
        &WeightFile::open(tiny_weights()).unwrap(),
        false,
    )
    .unwrap();
    let alone = engine
        .run(
            &good.to_inputs(&cfg),
            &CallOptions {
                steps: 2,
                ..Default::default()
            },
        )
        .unwrap();
    assert_eq!(
        g.actions.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        alone.action.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        "the finite sample's reply is what it gets alone"
    );
    let b = b.expect_err("the non-finite request gets an error frame");
    assert!(
        b.text.contains("non-finite result") && b.text.contains("`action`"),
        "{b:?}"
    );
    assert_eq!(b.close_code, Some(1011));
    let (st, log) = server.terminate();
    assert!(st.success(), "{log}");
}
