//! Size bounds (src/model/bounds.rs): absurd sizes from a config or the
//! command line are named errors with rc 1, never an allocation abort; and
//! the `vl/hidden` shape message names n instead of printing 1.

mod common;

use ewam::models::ewam::bounds::{self, Shape, MAX_DIM};
use ewam::models::ewam::Config;
use ewam::serve::observation::{parse, Limits};
use ewam::Error;
use serde_json::{json, Value};

use common::files::{edited, scratch, tiny_weights};
use common::serve::{encode, f32_nd, Obs};

/// Run the `ewam` binary; (rc, stderr). Expected to fail before touching
/// the GPU, so it runs without an adapter too.
fn ewam(args: &[&str]) -> (Option<i32>, String) {
    let out = common::command(env!("CARGO_BIN_EXE_ewam"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// rc 1 with a named error naming `needle`, no abort, no backtrace.
fn assert_named_failure(args: &[&str], needle: &str) {
    let (rc, err) = ewam(args);
    println!("ewam {}: rc {rc:?}\n{err}", args.join(" "));
    assert_eq!(rc, Some(1), "rc (None: killed by a signal):\n{err}");
    assert!(err.contains("error: "), "{err}");
    assert!(err.contains(needle), "expected {needle:?} in:\n{err}");
    for bad in ["memory allocation", "backtrace", "panicked", "core dumped"] {
        assert!(!err.contains(bad), "{bad:?} in:\n{err}");
    }
}

#[test]
fn init_inputs_with_a_huge_batch_is_a_named_error() {
    let dir = scratch("bounds_batch");
    let out = dir.join("i.safetensors");
    let w = tiny_weights();
    let args = [
        "init-inputs",
        "--weights",
        w.to_str().unwrap(),
        "--batch",
        "1000000000",
        "--out",
        out.to_str().unwrap(),
    ];
    assert_named_failure(&args, "`--batch`: 1000000000 is over the bound 65536");
    assert!(!out.exists());
}

#[test]
fn init_inputs_with_huge_vl_tokens_is_a_named_error() {
    let dir = scratch("bounds_vl");
    let out = dir.join("i.safetensors");
    let w = tiny_weights();
    let args = [
        "init-inputs",
        "--weights",
        w.to_str().unwrap(),
        "--vl-tokens",
        "100000000",
        "--out",
        out.to_str().unwrap(),
    ];
    assert_named_failure(&args, "`--vl-tokens`: 100000000 is over the bound 1048576");
    // Within each flag's bound, but the product over u32 indexing.
    let args = [
        "init-inputs",
        "--weights",
        w.to_str().unwrap(),
        "--batch",
        "60000",
        "--vl-tokens",
        "1000000",
        "--out",
        out.to_str().unwrap(),
    ];
    assert_named_failure(&args, "`--batch/--vl-tokens`: vl.hidden");
    assert!(!out.exists());
}

#[test]
fn a_config_with_a_huge_latent_height_is_a_named_error() {
    let dir = scratch("bounds_latent");
    let w = edited("tiny-isolated", "model", &dir, "m.safetensors", |h, _| {
        let text = h["__metadata__"]["ewam.config"].as_str().unwrap();
        let mut c: Value = serde_json::from_str(text).unwrap();
        c["video"]["latent_height"] = json!(1u64 << 31);
        h["__metadata__"]["ewam.config"] = Value::String(c.to_string());
    });
    let out = dir.join("i.safetensors");
    let args = [
        "init-inputs",
        "--weights",
        w.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    assert_named_failure(
        &args,
        "config field `video.latent_height`: 2147483648 is over the bound 65536",
    );
    assert!(!out.exists());
}

/// Set the dotted `field` of the tiny config's JSON to `value`.
fn with_field(field: &str, value: u64) -> String {
    let mut root: Value = serde_json::from_str(&Config::tiny().to_json()).unwrap();
    let mut v = &mut root;
    let parts: Vec<&str> = field.split('.').collect();
    for p in &parts[..parts.len() - 1] {
        v = v.get_mut(*p).unwrap();
    }
    let last = parts[parts.len() - 1];
    v[last] = if last == "patch" {
        json!([1, value, 2])
    } else {
        json!(value)
    };
    root.to_string()
}

#[test]
fn every_bounded_config_field_just_over_its_bound_is_named() {
    let fields: Vec<&str> = bounds::config_fields(&Config::tiny())
        .into_iter()
        .map(|(f, _)| f)
        .collect();
    assert_eq!(fields.len(), 23, "{fields:?}");
    for field in fields {
        let over = MAX_DIM as u64 + 2; // even, and divisible by the tiny patch
        let c = Config::from_json(&with_field(field, over)).unwrap();
        match c.validate() {
            Err(Error::Config { field: f, message }) => {
                assert_eq!(f, field, "{message}");
                assert!(
                    message.contains(&format!("{over} is over the bound {MAX_DIM}")),
                    "{field}: {message}"
                );
            }
            other => panic!("{field} = {over}: expected a config error, got {other:?}"),
        }
        // And exactly at the field bound the field check itself passes (a
        // product check may still name it, but never as over 2^16).
        let at = Config::from_json(&with_field(field, MAX_DIM as u64)).unwrap();
        if let Err(Error::Config { message, .. }) = at.validate() {
            assert!(
                !message.contains("of every size field"),
                "{field}: {message}"
            );
        }
    }
}

#[test]
fn products_of_bounded_fields_are_named() {
    type Edit = Box<dyn Fn(&mut Config)>;
    let cases: Vec<(&str, &str, Edit)> = vec![
        ("head_dim", "heads x head_dim", Box::new(|c| c.heads = 4096)),
        (
            "video.dim",
            "video.time_projection.1.weight [6 dim, dim]",
            Box::new(|c| c.video.dim = 30000),
        ),
        (
            "video.future_frames",
            "video.noise",
            Box::new(|c| {
                c.video.future_frames = MAX_DIM;
                c.video.latent_height = 1 << 14;
                c.video.latent_width = 1 << 14;
            }),
        ),
        (
            "video.patch",
            "patch features",
            Box::new(|c| {
                c.video.latent_channels = 4096;
                c.video.patch = [1, 8, 8];
                c.video.latent_height = 64;
                c.video.latent_width = 64;
            }),
        ),
        (
            "action.ffn_dim",
            "action FFN rows",
            Box::new(|c| {
                c.action.chunk = MAX_DIM;
                c.action.ffn_dim = MAX_DIM;
            }),
        ),
    ];
    for (field, what, edit) in cases {
        let mut c = Config::tiny();
        edit(&mut c);
        match c.validate() {
            Err(Error::Config { field: f, message }) => {
                println!("{f}: {message}");
                assert_eq!(f, field, "{message}");
                assert!(message.contains(what), "{message}");
            }
            other => panic!("{field}: expected a config error, got {other:?}"),
        }
    }
    for p in ewam::models::ewam::config::PRESETS {
        Config::preset(p).unwrap().validate().unwrap();
    }
}

#[test]
fn call_shapes_are_bounded_by_flag() {
    let cfg = Config::tiny();
    let shape = |b, n, lt, st| Shape {
        batch: ("--batch", b),
        vl_tokens: ("--vl-tokens", n),
        text_len: ("--max-text-len", lt),
        steps: ("--steps", st),
    };
    bounds::check_shape(&cfg, "t", &shape(8, 192, 0, 16)).unwrap();
    let cases = [
        (shape(bounds::MAX_BATCH + 1, 1, 0, 1), "--batch"),
        (shape(1, bounds::MAX_VL_TOKENS + 1, 0, 1), "--vl-tokens"),
        (shape(1, 1, bounds::MAX_TEXT_LEN + 1, 1), "--max-text-len"),
        (shape(1, 1, 0, bounds::MAX_STEPS + 1), "--steps"),
        (shape(60000, 1 << 20, 0, 1), "--batch/--vl-tokens"),
        (shape(60000, 1, 1 << 20, 1), "--batch/--max-text-len"),
    ];
    for (s, flag) in cases {
        match bounds::check_shape(&cfg, "t", &s) {
            Err(Error::Argument {
                argument, message, ..
            }) => {
                println!("{argument}: {message}");
                assert_eq!(argument, flag, "{message}");
            }
            other => panic!("{s:?}: expected an argument error, got {other:?}"),
        }
    }
}

#[test]
fn steps_over_the_bound_are_refused_by_the_call_options() {
    let opts = ewam::models::ewam::call::CallOptions {
        steps: bounds::MAX_STEPS + 1,
        ..Default::default()
    };
    match opts.validate(&Config::tiny()) {
        Err(Error::Argument { argument, .. }) => assert_eq!(argument, "--steps"),
        other => panic!("expected an argument error, got {other:?}"),
    }
}

#[test]
fn a_misshapen_vl_hidden_names_n_not_one() {
    let cfg = Config::tiny();
    let limits = Limits {
        vl_tokens: 16,
        max_text_len: 0,
        rtc: false,
    };
    let mut fields = Obs::random(&cfg, 9, 1, 0).fields(&cfg);
    fields.retain(|(k, _)| k != "vl/hidden");
    // 3 source layers where the model has 2: n is not fixed by the shape.
    fields.push((
        "vl/hidden".into(),
        f32_nd(&[3, 9, 40], &vec![0.0; 3 * 9 * 40]),
    ));
    let e = parse(&cfg, &limits, &encode(&fields)).unwrap_err();
    let msg = e.to_string();
    println!("{msg}");
    assert!(msg.contains("shape [2, n, 40]"), "{msg}");
    assert!(msg.contains("[3, 9, 40]"), "{msg}");
    assert!(!msg.contains("[2, 1, 40]"), "{msg}");
}
