//! `ewam serve --vl DIR` end to end, as a separate process on a loopback
//! port: pixel observations (`observation/image`, `observation/wrist_image`,
//! `prompt`) against `ewam infer --vl DIR --image ... --prompt ...` on the
//! same pixels (written as PNG), the VL cache (a hit equals the miss and a
//! server without a cache bit for bit), concurrent pixel clients batched
//! (replies equal to each observation alone), precomputed `vl/hidden` still
//! served, and every bad image or prompt answered by an error frame naming
//! the problem (then close 1011).
//!
//! Model: a random tiny bundle, `ewam init-weights --preset tiny --seed 1
//! --out W --vl-out DIR` (the tiny Qwen3-VL fits the tiny policy).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use ewam::files::arrays::{Array, Arrays};
use ewam::kernels::rng::SplitMix64;
use ewam::models::ewam::{Config, WeightFile};
use rmpv::Value;

use common::cli::run_ok;
use common::files;
use common::serve::{
    action_phase, bad_image_cases, bits, concurrently, encode, encode_with, expect_named_errors,
    f32_nd, fields_json, infer_command, meta, np_int64, openpi_client_check, openpi_python,
    pixel_fields, run_infer, runtime, script_reply, u8_nd, Client, Fields, Image, Obs, Rejected,
    Reply, ServerProcess,
};

const PROMPT: &str = "pick up the red block";
const OTHER_PROMPT: &str = "put the cup on the plate, then wave";

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

/// The bundle of this test binary: `(policy weights, Qwen3-VL directory)`.
fn bundle() -> &'static (PathBuf, PathBuf) {
    static B: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    B.get_or_init(|| {
        let dir = files::scratch("serve-vl-bundle");
        let (w, vl) = (dir.join("w.safetensors"), dir.join("vl"));
        run_ok(
            Command::new(exe())
                .args(["init-weights", "--preset", "tiny", "--seed", "1", "--out"])
                .arg(&w)
                .arg("--vl-out")
                .arg(&vl),
        );
        (w, vl)
    })
}

fn cfg() -> Config {
    WeightFile::open(&bundle().0).unwrap().config().clone()
}

/// `ewam serve --weights W --vl DIR ARGS`.
fn vl_server(args: &[&str]) -> ServerProcess {
    let (w, vl) = bundle();
    let mut all = vec!["--vl", vl.to_str().unwrap()];
    all.extend_from_slice(args);
    ServerProcess::start(exe(), w, &all)
}

/// This binary's salt of the images' seeds ([`Image::list`]).
const IMAGE_SALT: u64 = 0x1234_5678;

/// A pixel observation: image(s), an instruction, the policy's own inputs.
#[derive(Debug, Clone)]
struct PixelObs {
    images: Vec<Image>,
    prompt: String,
    cond: Vec<f32>,
    state: Vec<f32>,
    /// `observation/state` (openpi's name) or `action/state`.
    state_key: &'static str,
    seed: u64,
}

impl PixelObs {
    fn random(cfg: &Config, sizes: &[(usize, usize)], prompt: &str, seed: u64) -> PixelObs {
        let mut rng = SplitMix64::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        PixelObs {
            images: Image::list(sizes, seed, IMAGE_SALT),
            prompt: prompt.into(),
            cond: rng.normals(cfg.cond_latent_len()),
            state: rng.normals(cfg.action.state_dim),
            state_key: if seed % 2 == 0 {
                "observation/state"
            } else {
                "action/state"
            },
            seed,
        }
    }

    fn fields(&self, cfg: &Config) -> Fields {
        let v = &cfg.video;
        let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
        let mut out = pixel_fields(&self.images, &self.prompt);
        out.push((
            "video/cond_latent".into(),
            f32_nd(&[c, v.cond_frames, h, w], &self.cond),
        ));
        out.push((
            self.state_key.into(),
            f32_nd(&[cfg.action.state_dim], &self.state),
        ));
        out.push(("seed".into(), np_int64(self.seed)));
        out
    }

    fn msg(&self, cfg: &Config) -> Vec<u8> {
        encode(&self.fields(cfg))
    }

    /// `ewam infer --vl DIR --image PNG.. --prompt P --seed S --steps STEPS`.
    fn infer(&self, cfg: &Config, steps: usize, dir: &Path, name: &str) -> (Vec<f32>, f32) {
        let (w, vl) = bundle();
        let v = &cfg.video;
        let (c, h, wd) = (v.latent_channels, v.latent_height, v.latent_width);
        let mut arrays = Arrays::new();
        let cond = Array::f32(&[1, c, v.cond_frames, h, wd], self.cond.clone());
        arrays.insert("video.cond_latent".into(), cond);
        let state = Array::f32(&[1, cfg.action.state_dim], self.state.clone());
        arrays.insert("action.state".into(), state);
        let (mut cmd, out) = infer_command(exe(), w, &arrays, steps, self.seed, dir, name);
        cmd.arg("--vl").arg(vl).args(["--prompt", &self.prompt]);
        for (i, img) in self.images.iter().enumerate() {
            let png = dir.join(format!("{name}-image{i}.png"));
            img.save_png(&png);
            cmd.arg("--image").arg(&png);
        }
        action_phase(&run_infer((cmd, out)))
    }
}

/// The reply's actions and phase against `ewam infer`'s, within 1e-6.
fn assert_close(what: &str, reply: &Reply, (action, phase): &(Vec<f32>, f32)) {
    assert_eq!(reply.actions.len(), action.len(), "{what}: actions length");
    let (worst, err) = common::data::max_abs_worst(&reply.actions, action);
    let phase_err = (reply.phase - phase).abs();
    eprintln!("{what}: worst action error {err:e} at index {worst}, phase error {phase_err:e}");
    assert!(
        err <= 1e-6,
        "{what}: action {worst} differs by {err} from ewam infer"
    );
    assert!(phase_err <= 1e-6, "{what}: phase differs by {phase_err}");
}

/// `ewam infer` (no front end) on a precomputed observation's arrays.
fn infer_precomputed(obs: &Obs, cfg: &Config, steps: usize, dir: &Path) -> Vec<f32> {
    let arrays = obs.to_arrays(cfg);
    let seed = obs.seed.unwrap_or(0);
    let (w, _) = bundle();
    let out = run_infer(infer_command(exe(), w, &arrays, steps, seed, dir, "pre"));
    action_phase(&out).0
}

/// Metadata; image + prompt (one and two images, one resized, both state keys) against
/// `ewam infer --vl` within 1e-6; a repeated observation (a cache hit) bit
/// for bit equal to its first answer and to a server without a cache; a
/// precomputed `vl/hidden` observation on the same server.
#[test]
fn pixel_replies_match_ewam_infer_and_the_cache_is_exact() {
    if common::ctx().is_none() {
        return;
    }
    let steps = 2;
    let cfg = cfg();
    let dir = files::scratch("serve-vl-infer");
    let args = ["--steps", "2", "--max-batch", "2", "--batch-window-ms", "0"];
    let mut server = vl_server(&[&args[..], &["--vl-tokens", "64"]].concat());
    let a = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 7);
    let b = PixelObs::random(&cfg, &[(64, 32), (32, 32)], OTHER_PROMPT, 8);
    let c = PixelObs::random(&cfg, &[(96, 64)], PROMPT, 9);
    // Resized by the preprocessing (sides not multiples of 32): the same
    // resize in both paths.
    let d = PixelObs::random(&cfg, &[(50, 70)], OTHER_PROMPT, 10);
    let pre = Obs::random(&cfg, 9, 21, 0);
    let rt = runtime();
    let (first, repeat) = rt.block_on(async {
        let mut cl = Client::connect(server.addr).await;
        let fe = meta(&cl.metadata, "front_end");
        assert_eq!(meta(fe, "prompt"), &Value::Boolean(true));
        let keys = meta(fe, "image_keys").as_array().unwrap();
        assert_eq!(keys[0].as_str(), Some("observation/image"));
        assert_eq!(keys[1].as_str(), Some("observation/wrist_image"));
        let first = cl.infer(a.msg(&cfg)).await.unwrap();
        assert_eq!(first.batch_size, 1);
        assert_close("one image", &first, &a.infer(&cfg, steps, &dir, "a"));
        let repeat = cl.infer(a.msg(&cfg)).await.unwrap();
        let rb = cl.infer(b.msg(&cfg)).await.unwrap();
        assert_close("image + wrist image", &rb, &b.infer(&cfg, steps, &dir, "b"));
        let rc = cl.infer(c.msg(&cfg)).await.unwrap();
        assert_close("96 x 64 image", &rc, &c.infer(&cfg, steps, &dir, "c"));
        let rd = cl.infer(d.msg(&cfg)).await.unwrap();
        assert_close(
            "50 x 70 image, resized",
            &rd,
            &d.infer(&cfg, steps, &dir, "d"),
        );
        let rp = cl.infer(pre.to_msg(&cfg)).await.unwrap();
        let want = infer_precomputed(&pre, &cfg, steps, &dir);
        assert_eq!(
            bits(&rp.actions),
            bits(&want),
            "precomputed vl/hidden vs ewam infer"
        );
        (first, repeat)
    });
    assert_eq!(
        bits(&repeat.actions),
        bits(&first.actions),
        "cache hit vs miss"
    );
    assert_eq!(
        repeat.phase.to_bits(),
        first.phase.to_bits(),
        "cache hit phase"
    );
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("VL hidden states: 4 computed, 1 reused"),
        "{log}"
    );

    // No cache: the same observation is computed again, bit for bit.
    let mut uncached = vl_server(&[&args[..], &["--vl-tokens", "64", "--vl-cache", "0"]].concat());
    let again = rt.block_on(async {
        let mut cl = Client::connect(uncached.addr).await;
        let x = cl.infer(a.msg(&cfg)).await.unwrap();
        let y = cl.infer(a.msg(&cfg)).await.unwrap();
        assert_eq!(bits(&x.actions), bits(&y.actions), "uncached twice");
        x
    });
    assert_eq!(
        bits(&again.actions),
        bits(&first.actions),
        "uncached vs cached server"
    );
    let (status, log) = uncached.terminate();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("VL hidden states: 2 computed, 0 reused"),
        "{log}"
    );
}

/// `--vl-cache 1` keeps one result: A, A (hit), B (evicts A), A (computed
/// again); every answer to A is the same bit for bit.
#[test]
fn the_cache_holds_at_most_vl_cache_entries() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let args = [
        "--steps",
        "1",
        "--max-batch",
        "1",
        "--vl-tokens",
        "64",
        "--vl-cache",
        "1",
    ];
    let mut server = vl_server(&args);
    let a = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 41);
    let b = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 42);
    let rt = runtime();
    rt.block_on(async {
        let mut c = Client::connect(server.addr).await;
        let first = c.infer(a.msg(&cfg)).await.unwrap();
        for what in ["hit", "after eviction"] {
            if what == "after eviction" {
                c.infer(b.msg(&cfg)).await.unwrap();
            }
            let r = c.infer(a.msg(&cfg)).await.unwrap();
            assert_eq!(bits(&r.actions), bits(&first.actions), "{what}");
        }
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("VL hidden states: 3 computed, 1 reused"),
        "{log}"
    );
}

/// Concurrent pixel clients share calls: 4 clients, 3 requests each, two
/// prompt lengths (grouped apart by N) and two clients sending identical
/// observations; every reply equals its observation alone (batch 1 on a
/// server without a cache) bit for bit.
#[test]
fn concurrent_pixel_clients_batch_and_get_their_own_answers() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let common_args = [
        "--steps",
        "2",
        "--max-batch",
        "4",
        "--vl-tokens",
        "64",
        "--vl-cache",
        "0",
    ];
    let mut server = vl_server(&[&common_args[..], &["--batch-window-ms", "200"]].concat());
    let obs: Vec<Vec<PixelObs>> = (0..4u64)
        .map(|cl| {
            (0..3u64)
                .map(|r| {
                    let prompt = if cl == 3 { OTHER_PROMPT } else { PROMPT };
                    // Clients 0 and 1 send the same observations.
                    let seed = 100 + cl.max(1) * 10 + r;
                    PixelObs::random(&cfg, &[(64, 64)], prompt, seed)
                })
                .collect()
        })
        .collect();
    let msgs = obs
        .iter()
        .map(|list| list.iter().map(|o| o.msg(&cfg)).collect())
        .collect();
    let replies = concurrently(server.addr, msgs);
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    eprintln!("{}", log.lines().last().unwrap_or(""));
    let sizes: Vec<Vec<usize>> = replies
        .iter()
        .map(|l| l.iter().map(|r| r.batch_size).collect())
        .collect();
    eprintln!("batch sizes by client: {sizes:?}");
    assert!(
        sizes.iter().flatten().any(|&s| s > 1),
        "no call carried more than one client: {sizes:?}"
    );
    // Each observation alone.
    let rt = runtime();
    let mut alone = vl_server(&[&common_args[..], &["--batch-window-ms", "0"]].concat());
    rt.block_on(async {
        let mut c = Client::connect(alone.addr).await;
        for (cl, list) in obs.iter().enumerate() {
            for (r, o) in list.iter().enumerate() {
                let want = c.infer(o.msg(&cfg)).await.unwrap();
                assert_eq!(want.batch_size, 1);
                let got = &replies[cl][r];
                let what = format!("client {cl} request {r} (batch {})", got.batch_size);
                assert_eq!(bits(&got.actions), bits(&want.actions), "{what}");
                assert_eq!(got.phase.to_bits(), want.phase.to_bits(), "{what}: phase");
            }
        }
    });
    let (status, log) = alone.terminate();
    assert!(status.success(), "{log}");
}

/// Bad variants of `good` (on a server with `--vl-tokens 64`): `(case,
/// message, what the error frame must contain)`.
fn bad_cases(cfg: &Config, good: &PixelObs) -> Vec<(&'static str, Vec<u8>, &'static str)> {
    let set = |key: &str, v: Value| encode_with(good.fields(cfg), key, v);
    let drop_key = |key: &str| {
        let mut f = good.fields(cfg);
        f.retain(|(k, _)| k != key);
        encode(&f)
    };
    let pre = Obs::random(cfg, 9, 1, 0).fields(cfg);
    let with_hidden = {
        let mut f = good.fields(cfg);
        f.push(pre.iter().find(|(k, _)| k == "vl/hidden").unwrap().clone());
        encode(&f)
    };
    let mut cases = bad_image_cases(set);
    cases.extend([
        (
            "data shorter than the shape",
            set("observation/image", u8_nd(&[8, 8, 3], vec![0; 100])),
            "`observation/image`: `data` holds 100 bytes, but shape [8, 8, 3]",
        ),
        ("missing prompt", drop_key("prompt"), "`prompt`: missing"),
        (
            "prompt not a string",
            set("prompt", Value::from(3)),
            "`prompt`: expected a string (the instruction), got the integer 3",
        ),
        (
            "image and vl/hidden",
            with_hidden,
            "`observation/image`: given together with `vl/hidden`",
        ),
        (
            "more VL tokens than --vl-tokens",
            set(
                "observation/image",
                Image::random(256, 256, 5 ^ IMAGE_SALT).value(),
            ),
            "`prompt`: with the image(s), 87 VL tokens (23 text + 64 image tokens), more than the 64",
        ),
        (
            "prompt over 64 KiB",
            set("prompt", Value::from("a".repeat(64 * 1024 + 1))),
            "`prompt`: 65537 bytes, over the limit of 65536 bytes",
        ),
        (
            "neither pixels nor vl/hidden",
            {
                let mut f = good.fields(cfg);
                f.retain(|(k, _)| k != "observation/image" && k != "prompt");
                encode(&f)
            },
            "`observation/image`: missing: send the camera image and a prompt",
        ),
        (
            "observation/state and action/state",
            set("observation/state", f32_nd(&[cfg.action.state_dim], &good.state)),
            "`observation/state`: given with `action/state`",
        ),
        (
            "wrist image without the image",
            {
                let mut f = good.fields(cfg);
                f[0].0 = "observation/wrist_image".into();
                encode(&f)
            },
            "`observation/image`: missing (observation/wrist_image is given",
        ),
    ]);
    cases
}

/// Bad images and prompts: an error frame naming the field and the problem,
/// close 1011, and the server keeps answering.
#[test]
fn bad_pixel_observations_get_named_errors() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let mut server = vl_server(&["--steps", "1", "--max-batch", "1", "--vl-tokens", "64"]);
    let good = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 3);
    let cases = bad_cases(&cfg, &good);
    let rt = runtime();
    rt.block_on(async {
        expect_named_errors(server.addr, cases).await;
        let mut c = Client::connect(server.addr).await;
        c.infer(good.msg(&cfg))
            .await
            .expect("a good observation after the bad ones");
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}

/// Pixel keys on a server without `--vl`: an error saying to start it with
/// `--vl`; the metadata's `front_end` is nil.
#[test]
fn pixels_without_vl_say_to_start_the_server_with_vl() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let good = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 3);
    let rt = runtime();
    let mut plain = ServerProcess::start(exe(), &bundle().0, &["--steps", "1", "--max-batch", "1"]);
    rt.block_on(async {
        let mut c = Client::connect(plain.addr).await;
        assert_eq!(meta(&c.metadata, "front_end"), &Value::Nil);
        match c.infer(good.msg(&cfg)).await {
            Ok(r) => panic!("pixels without --vl: got a reply {r:?}"),
            Err(Rejected { text, close_code }) => {
                assert!(text.contains("`observation/image`: this server has no VL front end: start it with --vl DIR"), "{text}");
                assert_eq!(close_code, Some(1011));
            }
        }
    });
    let (status, log) = plain.terminate();
    assert!(status.success(), "{log}");
}

/// openpi's own Python client (`tools/openpi_client_check.py`) sends
/// pixel observations as NumPy packs them (uint8 images, a Python `str`
/// prompt): replies within 1e-6 of `ewam infer --vl`, a float32 image
/// raised as an exception with close 1011.
#[test]
fn openpi_client_sends_images_and_a_prompt() {
    if common::ctx().is_none() {
        return;
    }
    let Some(python) = openpi_python() else {
        return;
    };
    let cfg = cfg();
    let steps = 2;
    let args = ["--steps", "2", "--max-batch", "1", "--vl-tokens", "64"];
    let mut server = vl_server(&args);
    let good = [
        PixelObs::random(&cfg, &[(64, 64)], PROMPT, 31),
        PixelObs::random(&cfg, &[(32, 64), (64, 32)], OTHER_PROMPT, 32),
    ];
    let mut bad = good[0].fields(&cfg);
    bad[0].1 = f32_nd(&[8, 8, 3], &[0.5; 192]);
    let cases = serde_json::json!({
        "good": good.iter().map(|o| fields_json(o.fields(&cfg))).collect::<Vec<_>>(),
        "bad": [{"obs": fields_json(bad), "expect": "`observation/image`: dtype <f4 (float32)"}],
    });
    let dir = files::scratch("serve-vl-openpi");
    let res = openpi_client_check(&python, &server, &cases, &dir);
    let fe = &res["metadata"]["front_end"];
    assert_eq!(fe["prompt"], serde_json::json!(true), "{fe}");
    for (i, (r, o)) in res["good"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&good)
        .enumerate()
    {
        let want = o.infer(&cfg, steps, &dir, &format!("py{i}"));
        assert_close(
            &format!("openpi client, observation {i}"),
            &script_reply(r),
            &want,
        );
    }
    let b = &res["bad"][0];
    assert_eq!(b["close_code"], 1011, "{b}");
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}

/// The server's peak resident memory (`VmHWM`), in bytes.
fn peak_rss(server: &ServerProcess) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    let kib: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib * 1024
}

/// Six concurrent 4096 x 4096 camera images (50 MB messages, inside the
/// message limit) on a server that accepts 64 VL tokens: each refused from
/// its size by the resize rule, naming the image and the token count,
/// before its pixels are copied or preprocessed (once ~0.8 GB and seconds
/// of CPU per request), the server's peak memory under 1 GB.
#[test]
fn huge_images_are_refused_before_preprocessing() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let mut server = vl_server(&["--steps", "1", "--max-batch", "1", "--vl-tokens", "64"]);
    let good = PixelObs::random(&cfg, &[(64, 64)], PROMPT, 3);
    let big = Image {
        height: 4096,
        width: 4096,
        data: vec![128; 4096 * 4096 * 3],
    };
    let msg = encode_with(good.fields(&cfg), "observation/image", big.value());
    let addr = server.addr;
    let rejected = runtime().block_on(async {
        let tasks: Vec<_> = (0..6)
            .map(|_| {
                let m = msg.clone();
                tokio::spawn(async move {
                    let mut c = Client::connect(addr).await;
                    c.infer(m).await.expect_err("refused")
                })
            })
            .collect();
        let mut out = Vec::new();
        for t in tasks {
            out.push(t.await.unwrap());
        }
        out
    });
    for r in &rejected {
        assert!(
            r.text.contains("`observation/image`")
                && r.text.contains("4096 x 4096 resizes to")
                && r.text.contains("more than the 64 VL tokens"),
            "{r:?}"
        );
    }
    let peak = peak_rss(&server);
    eprintln!("server peak RSS {:.0} MiB", peak as f64 / (1 << 20) as f64);
    assert!(peak < 1 << 30, "peak RSS {peak} bytes");
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}
