//! The metadata map a client receives on connect (openpi's `get_server_metadata`):
//! the server and its version, the adapter, the model configuration, the
//! action shape, the serving options, the message limit, every observation
//! key with its shape and whether it is required, and the front end's
//! description.
//!
//! `front_end` is nil without `--vl`. With `--vl DIR` it is `{model:
//! "qwen3-vl", models: ["qwen3-vl"], image_keys, vl_image_keys, prompt: true,
//! prompt_required: true, image_dtype: "uint8", max_image_pixels,
//! max_prompt_bytes, vl_cache, state_keys, state_dim, cond_latent: nil}`.
//! With `--bundle DIR` `models` is `["qwen3-vl", "wan2.2-vae"]` and
//! `cond_latent` is `{model: "wan2.2-vae", image_key: "observation/image",
//! canvas: [H, W], resize: "catmull-rom", range: [-1, 1], latent_shape: [C,
//! 1, h, w], precomputed_accepted: true}`; `observation.video/cond_latent.required`
//! is then false.

use super::backend::{observation, pixels, Config, RtcMode};
use super::options::ServeOptions;
use super::wire::{self, map, s};

/// The metadata's `front_end` entry: what a pixel observation carries
/// (`canvas`: the bundle's VAE canvas, `--bundle` only).
fn front_metadata(
    cfg: &Config,
    opts: &ServeOptions,
    canvas: Option<(usize, usize)>,
) -> rmpv::Value {
    if opts.vl.is_none() {
        return rmpv::Value::Nil;
    }
    let u = |x: usize| rmpv::Value::from(x as u64);
    let strs = |v: &[&str]| rmpv::Value::Array(v.iter().map(|k| s(k)).collect());
    let v = &cfg.video;
    let (models, cond) = match canvas {
        None => (strs(&["qwen3-vl"]), rmpv::Value::Nil),
        Some((h, w)) => (
            strs(&["qwen3-vl", "wan2.2-vae"]),
            map(vec![
                ("model", s("wan2.2-vae")),
                ("image_key", s(pixels::IMAGE_KEYS[0])),
                ("canvas", rmpv::Value::Array(vec![u(h), u(w)])),
                ("resize", s("catmull-rom")),
                (
                    "range",
                    rmpv::Value::Array(vec![rmpv::Value::F64(-1.0), rmpv::Value::F64(1.0)]),
                ),
                (
                    "latent_shape",
                    rmpv::Value::Array(vec![
                        u(v.latent_channels),
                        u(v.cond_frames),
                        u(v.latent_height),
                        u(v.latent_width),
                    ]),
                ),
                ("precomputed_accepted", rmpv::Value::Boolean(true)),
            ]),
        ),
    };
    map(vec![
        ("model", s("qwen3-vl")),
        ("models", models),
        ("image_keys", strs(&pixels::IMAGE_KEYS)),
        ("vl_image_keys", strs(&pixels::IMAGE_KEYS)),
        ("prompt", rmpv::Value::Boolean(true)),
        ("prompt_required", rmpv::Value::Boolean(true)),
        ("image_dtype", s("uint8")),
        ("max_image_pixels", u(crate::images::MAX_IMAGE_PIXELS)),
        ("max_prompt_bytes", u(pixels::MAX_PROMPT_BYTES)),
        ("vl_cache", u(opts.vl_cache)),
        ("state_keys", strs(&["observation/state", "action/state"])),
        ("state_dim", u(cfg.action.state_dim)),
        ("cond_latent", cond),
    ])
}

/// The metadata map sent on connect: the model `cfg` on `adapter`, served
/// with `opts` and messages of at most `message_limit` bytes (`canvas`: the
/// bundle's VAE canvas, `--bundle` only).
pub(super) fn metadata(
    cfg: &Config,
    adapter: &str,
    opts: &ServeOptions,
    message_limit: usize,
    canvas: Option<(usize, usize)>,
) -> rmpv::Value {
    let limits = opts.limits();
    let config_json: serde_json::Value =
        serde_json::from_str(&cfg.to_json()).unwrap_or(serde_json::Value::Null);
    let obs = rmpv::Value::Map(
        observation::key_shapes(cfg, &limits, opts.vl.is_some(), canvas.is_some())
            .into_iter()
            .map(|(k, shape, required)| {
                (
                    s(k),
                    map(vec![
                        (
                            "shape",
                            rmpv::Value::Array(shape.into_iter().map(rmpv::Value::from).collect()),
                        ),
                        ("required", rmpv::Value::Boolean(required)),
                    ]),
                )
            })
            .collect(),
    );
    let rtc = match &opts.rtc {
        None => rmpv::Value::Nil,
        Some(r) => map(vec![
            (
                "mode",
                s(match r.mode {
                    RtcMode::Inpaint => "inpaint",
                    RtcMode::Guided => "guided",
                }),
            ),
            ("horizon", rmpv::Value::from(r.horizon as u64)),
            ("beta", rmpv::Value::F64(r.beta)),
        ]),
    };
    let u = |x: usize| rmpv::Value::from(x as u64);
    map(vec![
        ("server", s("ewam-wgpu")),
        ("version", s(env!("CARGO_PKG_VERSION"))),
        ("adapter", s(adapter)),
        ("model", wire::from_json(&config_json)),
        (
            "action_shape",
            rmpv::Value::Array(vec![u(cfg.action.chunk), u(cfg.action.action_dim)]),
        ),
        ("steps", u(opts.steps)),
        ("max_batch", u(opts.max_batch)),
        (
            "batch_window_ms",
            rmpv::Value::F64(opts.batch_window.as_secs_f64() * 1e3),
        ),
        ("vl_tokens", u(opts.vl_tokens)),
        ("max_message_bytes", u(message_limit)),
        ("default_seed", u(0)),
        ("rtc", rtc),
        ("front_end", front_metadata(cfg, opts, canvas)),
        ("observation", obs),
    ])
}
