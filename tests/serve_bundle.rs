//! `ewam serve --bundle DIR` end to end, as a separate process on a loopback
//! port: pixel observations (`observation/image`, optional
//! `observation/wrist_image`, `prompt`, `observation/state`) without any
//! precomputed array; the bundle's Wan2.2 VAE encodes the camera image
//! (resized to the canvas) into `video.cond_latent` on the device, in the
//! same submission as Qwen3-VL and the policy.
//!
//! Reference: the same observation on `ewam serve --weights B/ewam.safetensors
//! --vl B/vl` with `video/cond_latent` from `ewam vae encode --vae B/vae
//! --weights B/ewam.safetensors --image PNG` (the image written losslessly),
//! within 1e-6. Also: the metadata reports the bundle's expectations,
//! openpi's Python client drives two concurrent clients (batched), a repeat
//! is a cache hit (no second encoding) bit for bit, a precomputed
//! `video/cond_latent` is accepted, and bad images get errors naming the key.
//!
//! Model: `ewam init-weights --preset tiny --seed 1 --bundle-out B`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use ewam::kernels::rng::SplitMix64;
use ewam::models::ewam::{Config, WeightFile};
use rmpv::Value;

use common::cli::run_ok;
use common::files;
use common::serve::{
    bad_image_cases, bits, encode, encode_with, expect_named_errors, f32_nd, fields_json, meta,
    np_int64, openpi_client_check, openpi_python, pixel_fields, runtime, script_reply, Client,
    Fields, Image, Obs, Reply, ServerProcess,
};

const PROMPT: &str = "pick up the red block";
const OTHER_PROMPT: &str = "put the cup on the plate, then wave";
/// Server flags of every test: small plans, VL rows of the tiny prompts.
const ARGS: [&str; 4] = ["--steps", "2", "--vl-tokens", "64"];

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_ewam")
}

/// The bundle directory of this test binary.
fn bundle() -> &'static PathBuf {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| {
        let dir = files::scratch("serve-bundle").join("bundle");
        run_ok(
            Command::new(exe())
                .args(["init-weights", "--preset", "tiny", "--seed", "1"])
                .arg("--bundle-out")
                .arg(&dir)
                .arg("--force"),
        );
        dir
    })
}

fn policy() -> PathBuf {
    bundle().join("ewam.safetensors")
}

fn cfg() -> Config {
    WeightFile::open(policy()).unwrap().config().clone()
}

/// The tiny bundle's canvas `(height, width)`: 16 pixels per latent pixel.
fn canvas(cfg: &Config) -> (usize, usize) {
    (16 * cfg.video.latent_height, 16 * cfg.video.latent_width)
}

fn bundle_server(extra: &[&str]) -> ServerProcess {
    ServerProcess::start_bundle(exe(), bundle(), &[&ARGS[..], extra].concat())
}

/// The reference server: the bundle's policy and Qwen3-VL, no VAE.
fn vl_server(extra: &[&str]) -> ServerProcess {
    let vl = bundle().join("vl");
    let mut all = vec!["--vl", vl.to_str().unwrap()];
    all.extend_from_slice(&ARGS);
    all.extend_from_slice(extra);
    ServerProcess::start(exe(), &policy(), &all)
}

/// This binary's salt of the images' seeds ([`Image::list`]).
const IMAGE_SALT: u64 = 0x0bad_cafe;

/// A robot's observation: camera image (+ wrist image), instruction, state.
#[derive(Debug, Clone)]
struct RobotObs {
    images: Vec<Image>,
    prompt: String,
    state: Vec<f32>,
    seed: u64,
}

impl RobotObs {
    fn random(cfg: &Config, sizes: &[(usize, usize)], prompt: &str, seed: u64) -> RobotObs {
        let mut rng = SplitMix64::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        RobotObs {
            images: Image::list(sizes, seed, IMAGE_SALT),
            prompt: prompt.into(),
            state: rng.normals(cfg.action.state_dim),
            seed,
        }
    }

    /// What a robot sends to a bundle's server: no precomputed array.
    fn fields(&self, cfg: &Config) -> Fields {
        let mut out = pixel_fields(&self.images, &self.prompt);
        out.push((
            "observation/state".into(),
            f32_nd(&[cfg.action.state_dim], &self.state),
        ));
        out.push(("seed".into(), np_int64(self.seed)));
        out
    }

    fn msg(&self, cfg: &Config) -> Vec<u8> {
        encode(&self.fields(cfg))
    }

    /// The same observation with a precomputed `video/cond_latent`.
    fn with_cond(&self, cfg: &Config, cond: &[f32]) -> Vec<u8> {
        let v = &cfg.video;
        let mut f = self.fields(cfg);
        f.push((
            "video/cond_latent".into(),
            f32_nd(
                &[
                    v.latent_channels,
                    v.cond_frames,
                    v.latent_height,
                    v.latent_width,
                ],
                cond,
            ),
        ));
        encode(&f)
    }

    /// `ewam vae encode --vae B/vae --weights B/ewam.safetensors --image
    /// PNG`: the camera image's condition latent, computed offline.
    fn vae_encode(&self, cfg: &Config, dir: &Path, name: &str) -> Vec<f32> {
        let png = dir.join(format!("{name}.png"));
        self.images[0].save_png(&png);
        let out = dir.join(format!("{name}-cond.safetensors"));
        run_ok(
            Command::new(exe())
                .args(["vae", "encode", "--vae"])
                .arg(bundle().join("vae"))
                .arg("--weights")
                .arg(policy())
                .arg("--image")
                .arg(&png)
                .arg("--out")
                .arg(&out)
                .arg("--force"),
        );
        let a = ewam::files::arrays::read_arrays(&out).unwrap();
        let c = a["video.cond_latent"].as_f32().unwrap().to_vec();
        assert_eq!(c.len(), cfg.cond_latent_len(), "{name}: latent size");
        c
    }
}

/// `got` against `want` within 1e-6 (actions and phase); true when equal bit
/// for bit.
fn assert_close(what: &str, got: &Reply, want: &Reply) -> bool {
    assert_eq!(got.actions.len(), want.actions.len(), "{what}: length");
    assert!(
        got.actions.iter().all(|x| x.is_finite()),
        "{what}: non-finite actions"
    );
    let (worst, err) = common::data::max_abs_worst(&got.actions, &want.actions);
    let phase_err = (got.phase - want.phase).abs();
    let exact = bits(&got.actions) == bits(&want.actions) && got.phase == want.phase;
    eprintln!("{what}: worst action error {err:e} at {worst}, phase error {phase_err:e}, bit-exact {exact}");
    assert!(err <= 1e-6, "{what}: action {worst} differs by {err}");
    assert!(phase_err <= 1e-6, "{what}: phase differs by {phase_err}");
    exact
}

/// The reference replies: each observation on the `--vl` server with the
/// latent of `ewam vae encode`.
fn reference(cfg: &Config, obs: &[&RobotObs], dir: &Path) -> Vec<(Reply, Vec<f32>)> {
    let conds: Vec<Vec<f32>> = obs
        .iter()
        .enumerate()
        .map(|(i, o)| o.vae_encode(cfg, dir, &format!("ref{i}")))
        .collect();
    let mut server = vl_server(&["--max-batch", "1", "--batch-window-ms", "0"]);
    let replies = runtime().block_on(async {
        let mut c = Client::connect(server.addr).await;
        let mut out = vec![];
        for (o, cond) in obs.iter().zip(&conds) {
            out.push(c.infer(o.with_cond(cfg, cond)).await.unwrap());
        }
        out
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    replies.into_iter().zip(conds).collect()
}

/// Metadata; pixels only (canvas-sized, resized, with a wrist image) against
/// the `--vl` server with `ewam vae encode`'s latent; a repeat is a cache
/// hit bit for bit; the precomputed latent is accepted on the bundle server.
#[test]
fn bundle_replies_match_vl_serving_with_the_vae_encoded_latent() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let (ch, cw) = canvas(&cfg);
    let dir = files::scratch("serve-bundle-ref");
    let a = RobotObs::random(&cfg, &[(ch, cw)], PROMPT, 7);
    let b = RobotObs::random(&cfg, &[(64, 64), (32, 64)], OTHER_PROMPT, 8);
    let c = RobotObs::random(&cfg, &[(50, 70)], PROMPT, 9);
    let want = reference(&cfg, &[&a, &b, &c], &dir);
    let mut server = bundle_server(&["--max-batch", "2", "--batch-window-ms", "0"]);
    let rt = runtime();
    rt.block_on(async {
        let mut cl = Client::connect(server.addr).await;
        let m = &cl.metadata;
        let fe = meta(m, "front_end");
        assert_eq!(meta(fe, "model").as_str(), Some("qwen3-vl"), "{fe}");
        let models: Vec<&str> = meta(fe, "models")
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(models, ["qwen3-vl", "wan2.2-vae"]);
        assert_eq!(meta(fe, "prompt_required"), &Value::Boolean(true));
        assert_eq!(
            meta(fe, "state_dim").as_u64(),
            Some(cfg.action.state_dim as u64)
        );
        let cond = meta(fe, "cond_latent");
        assert_eq!(meta(cond, "image_key").as_str(), Some("observation/image"));
        let canvas: Vec<u64> = meta(cond, "canvas")
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(canvas, [ch as u64, cw as u64]);
        assert_eq!(meta(cond, "precomputed_accepted"), &Value::Boolean(true));
        let obs = meta(m, "observation");
        let cl_meta = meta(obs, "video/cond_latent");
        assert_eq!(meta(cl_meta, "required"), &Value::Boolean(false));

        let mut exact = 0;
        for (name, o, (w, _)) in [
            ("canvas-sized image", &a, &want[0]),
            ("image + wrist image, resized for the VAE", &b, &want[1]),
            ("50 x 70 image, resized for both", &c, &want[2]),
        ] {
            let r = cl.infer(o.msg(&cfg)).await.unwrap();
            assert_eq!(r.shape, [cfg.action.chunk, cfg.action.action_dim]);
            exact += usize::from(assert_close(name, &r, w));
        }
        eprintln!("{exact} of 3 bundle replies bit-exact against the --vl server");
        let first = cl.infer(a.msg(&cfg)).await.unwrap();
        let again = cl.infer(a.msg(&cfg)).await.unwrap();
        assert_eq!(bits(&again.actions), bits(&first.actions), "cache hit");
        // A precomputed latent on the bundle server: used as given.
        let pre = cl.infer(a.with_cond(&cfg, &want[0].1)).await.unwrap();
        assert_close("precomputed video/cond_latent", &pre, &want[0].0);
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    // a, b and c encoded; the two repeats of a and the precomputed one
    // (same pixels and prompt: its VL hidden states) from the cache.
    assert!(
        log.contains("condition latents: 3 encoded by the VAE"),
        "{log}"
    );
    assert!(log.contains("Wan2.2 VAE encoder"), "{log}");
}

/// openpi's Python client: two clients at once (batched into shared
/// calls), each reply within 1e-6 of the `--vl` server's with `ewam vae
/// encode`'s latent; a float32 image raised as an error naming the key;
/// the metadata as Python sees it.
#[test]
fn openpi_clients_send_images_prompts_and_state_concurrently() {
    if common::ctx().is_none() {
        return;
    }
    let Some(python) = openpi_python() else {
        return;
    };
    let cfg = cfg();
    let (ch, cw) = canvas(&cfg);
    let dir = files::scratch("serve-bundle-openpi");
    // Two clients, three observations each, the same prompt (so the same N:
    // one group).
    let lists: Vec<Vec<RobotObs>> = (0..2u64)
        .map(|cl| {
            (0..3u64)
                .map(|r| {
                    let size = if r == 1 { (64, 64) } else { (ch, cw) };
                    RobotObs::random(&cfg, &[size], PROMPT, 200 + cl * 10 + r)
                })
                .collect()
        })
        .collect();
    let all: Vec<&RobotObs> = lists.iter().flatten().collect();
    let want = reference(&cfg, &all, &dir);
    let mut server = bundle_server(&["--max-batch", "2", "--batch-window-ms", "300"]);
    let mut bad = lists[0][0].fields(&cfg);
    bad[0].1 = f32_nd(&[8, 8, 3], &[0.5; 192]);
    let cases = serde_json::json!({
        "good": [fields_json(lists[0][0].fields(&cfg))],
        "bad": [{"obs": fields_json(bad), "expect": "`observation/image`: dtype <f4 (float32)"}],
        "concurrent": lists
            .iter()
            .map(|l| l.iter().map(|o| fields_json(o.fields(&cfg))).collect::<Vec<_>>())
            .collect::<Vec<_>>(),
    });
    let res = openpi_client_check(&python, &server, &cases, &dir);
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
    eprintln!("{}", log.lines().last().unwrap_or(""));
    let fe = &res["metadata"]["front_end"];
    assert_eq!(
        fe["models"],
        serde_json::json!(["qwen3-vl", "wan2.2-vae"]),
        "{fe}"
    );
    assert_eq!(
        fe["cond_latent"]["canvas"],
        serde_json::json!([ch, cw]),
        "{fe}"
    );
    let reply = |r: &serde_json::Value| -> Reply {
        assert_eq!(
            r["shape"],
            serde_json::json!([cfg.action.chunk, cfg.action.action_dim])
        );
        script_reply(r)
    };
    assert_close("openpi good", &reply(&res["good"][0]), &want[0].0);
    let b = &res["bad"][0];
    assert_eq!(b["close_code"], 1011, "{b}");
    let mut sizes = vec![];
    let mut k = 0;
    for (cl, list) in res["concurrent"].as_array().unwrap().iter().enumerate() {
        for (r, got) in list.as_array().unwrap().iter().enumerate() {
            let got = reply(got);
            sizes.push(got.batch_size);
            let what = format!("client {cl} request {r} (batch {})", got.batch_size);
            assert_close(&what, &got, &want[k].0);
            k += 1;
        }
    }
    eprintln!("batch sizes: {sizes:?}");
    assert_eq!(k, 6);
    assert!(
        sizes.iter().any(|&s| s > 1),
        "no call carried both clients: {sizes:?}"
    );
}

/// Bad images: an error frame naming the key and the problem, close 1011,
/// and the server keeps answering; precomputed `vl/hidden` observations
/// still need `video/cond_latent` (no image to encode).
#[test]
fn bad_images_on_a_bundle_get_named_errors() {
    if common::ctx().is_none() {
        return;
    }
    let cfg = cfg();
    let mut server = bundle_server(&["--max-batch", "1"]);
    let good = RobotObs::random(&cfg, &[(64, 64)], PROMPT, 3);
    let set = |key: &str, v: Value| encode_with(good.fields(&cfg), key, v);
    let no_cond = {
        let mut f = Obs::random(&cfg, 9, 1, 0).fields(&cfg);
        f.retain(|(k, _)| k != "video/cond_latent");
        encode(&f)
    };
    let mut cases = bad_image_cases(set);
    cases.extend([
        (
            "wrong state size",
            set("observation/state", f32_nd(&[1], &[0.0])),
            "`observation/state`",
        ),
        (
            "vl/hidden without video/cond_latent",
            no_cond,
            "`video/cond_latent`: missing",
        ),
    ]);
    let rt = runtime();
    rt.block_on(async {
        expect_named_errors(server.addr, cases).await;
        let mut c = Client::connect(server.addr).await;
        let r = c
            .infer(good.msg(&cfg))
            .await
            .expect("a good observation after the bad ones");
        assert!(r.actions.iter().all(|x| x.is_finite()));
        // A precomputed observation (vl/hidden and video/cond_latent).
        let pre = Obs::random(&cfg, 9, 1, 0);
        c.infer(pre.to_msg(&cfg))
            .await
            .expect("precomputed vl/hidden on a bundle server");
    });
    let (status, log) = server.terminate();
    assert!(status.success(), "{log}");
}
