//! One observation message -> the resolved inputs of one sample (B = 1),
//! its VL rows padded to the server's plan length.
//!
//! Keys are SPEC section 6's input names without the batch axis, `/` for `.`:
//!
//! ```text
//! vl/hidden          [source_layers, n, vl.dim]  float32|float16  required, 1 <= n <= plan VL tokens
//! vl/lengths         []                          integer          optional: n; in 1..=n
//! vl/image_mask      [n]                         uint8|bool|int   optional: all text; values 0/1
//! video/cond_latent  [C, cond_frames, H, W]      float            required
//! action/state       [state_dim]                 float            optional: zeros
//! video/noise        [C, future_frames, H, W]    float            optional: from `seed`
//! action/noise       [chunk, action_dim]         float            optional: from `seed`
//! text/context       [Lt, text_dim]              float            required iff video.cross_attn
//! rtc/prefix         [chunk, action_dim]         float            optional, with rtc/delay (server started with --rtc)
//! rtc/delay          []                          integer          in 0..=chunk
//! seed               []                          integer          optional: 0; in 0..2^64
//! ```
//!
//! Integer scalars may be plain msgpack integers, NumPy scalars or 0-d
//! arrays. Noise not given is drawn from `seed` with SPEC's generator exactly
//! as for a call on this observation alone (batch 1), so batching never
//! changes it.

use super::wire::{decode_observation, f32_array, int_scalar, mask_array, Field, FieldError};
use crate::io::{Array, Arrays, Inputs};
use crate::model::Config;
use crate::Error;

/// Observation keys and the SPEC input name each carries (`seed` has none).
pub const KEYS: &[(&str, &str)] = &[
    ("vl/hidden", "vl.hidden"),
    ("vl/lengths", "vl.lengths"),
    ("vl/image_mask", "vl.image_mask"),
    ("video/cond_latent", "video.cond_latent"),
    ("action/state", "action.state"),
    ("video/noise", "video.noise"),
    ("action/noise", "action.noise"),
    ("text/context", "text.context"),
    ("rtc/prefix", "rtc.prefix"),
    ("rtc/delay", "rtc.delay"),
    ("seed", ""),
];

/// What the server accepts beyond the model's own shapes.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// The plan's VL rows per sample: the longest VL sequence accepted.
    pub vl_tokens: usize,
    /// The most text-context rows accepted (cross-attention models).
    pub max_text_len: usize,
    /// Whether the server runs real-time chunking (accepts `rtc/*`).
    pub rtc: bool,
}

/// Requests that may share one forward pass: same text rows, same RTC use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct GroupKey {
    pub text_len: usize,
    pub rtc: bool,
}

/// One parsed request.
#[derive(Debug, Clone)]
pub struct Request {
    /// Batch 1, `vl_tokens` = the plan's, noise resolved.
    pub inputs: Inputs,
    pub key: GroupKey,
}

/// Parse and check one observation message.
pub fn parse(cfg: &Config, limits: &Limits, bytes: &[u8]) -> Result<Request, FieldError> {
    let fields = decode_observation(bytes)?;
    for (name, _) in &fields {
        if !KEYS.iter().any(|(k, _)| k == name) {
            let keys: Vec<&str> = KEYS.iter().map(|(k, _)| *k).collect();
            return Err(FieldError::field(
                name,
                format!("not an observation key; expected {}", keys.join(", ")),
            ));
        }
    }
    let get = |name: &str| fields.iter().find(|(n, _)| n == name).map(|(_, f)| f);
    let required =
        |name: &str| get(name).ok_or_else(|| FieldError::field(name, "missing (a required input)"));
    let v = &cfg.video;
    let a = &cfg.action;
    let (s_l, dvl, np) = (cfg.vl.source_layers, cfg.vl.dim, limits.vl_tokens);

    // vl/hidden fixes n, the sample's VL rows.
    let hidden = required("vl/hidden")?;
    let n = match hidden {
        Field::Array(arr) if arr.shape.len() == 3 && arr.shape[0] == s_l && arr.shape[2] == dvl => {
            arr.shape[1]
        }
        _ => 0,
    };
    let meaning = format!("source_layers, VL tokens n with 1 <= n <= {np}, vl.dim");
    if n > np {
        return Err(FieldError::field(
            "vl/hidden",
            format!(
                "{n} VL tokens, more than the {np} this server pads every observation to (start it with a larger --vl-tokens)"
            ),
        ));
    }
    let hidden = f32_array("vl/hidden", hidden, &[s_l, n.max(1), dvl], &meaning)?;

    let length = match get("vl/lengths") {
        None => n,
        Some(f) => int_scalar(
            "vl/lengths",
            f,
            1..=n as i128,
            &format!("valid VL tokens, at most the n = {n} rows of vl/hidden"),
        )? as usize,
    };
    let mask = match get("vl/image_mask") {
        None => vec![0u8; n],
        Some(f) => mask_array("vl/image_mask", f, &[n], "n, the VL tokens of vl/hidden")?,
    };
    let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
    let cond = f32_array(
        "video/cond_latent",
        required("video/cond_latent")?,
        &[c, v.cond_frames, h, w],
        "C, cond_frames, H, W",
    )?;
    let optional =
        |name: &str, shape: &[usize], meaning: &str| -> Result<Option<Vec<f32>>, FieldError> {
            get(name)
                .map(|f| f32_array(name, f, shape, meaning))
                .transpose()
        };
    let state = optional("action/state", &[a.state_dim], "state_dim")?;
    let video_noise = optional(
        "video/noise",
        &[c, v.future_frames, h, w],
        "C, future_frames, H, W",
    )?;
    let action_noise = optional(
        "action/noise",
        &[a.chunk, a.action_dim],
        "chunk, action_dim",
    )?;

    let text = match (v.cross_attn, get("text/context")) {
        (false, None) => None,
        (false, Some(_)) => {
            return Err(FieldError::field(
                "text/context",
                "given, but the model has no cross-attention (video.cross_attn = false)",
            ))
        }
        (true, None) => {
            return Err(FieldError::field(
                "text/context",
                "missing (required: the model has video.cross_attn = true)",
            ))
        }
        (true, Some(f)) => {
            let lt = match f {
                Field::Array(arr) if arr.shape.len() == 2 && arr.shape[1] == v.text_dim => {
                    arr.shape[0]
                }
                _ => 0,
            };
            if lt > limits.max_text_len {
                return Err(FieldError::field(
                    "text/context",
                    format!(
                        "{lt} rows, more than the server's --max-text-len {}",
                        limits.max_text_len
                    ),
                ));
            }
            let meaning = format!(
                "text rows Lt with 1 <= Lt <= {}, text_dim",
                limits.max_text_len
            );
            let t = f32_array("text/context", f, &[lt.max(1), v.text_dim], &meaning)?;
            Some((lt, t))
        }
    };

    let rtc = match (get("rtc/prefix"), get("rtc/delay")) {
        (None, None) => None,
        (Some(_), None) => {
            return Err(FieldError::field(
                "rtc/delay",
                "missing (rtc/prefix is given)",
            ))
        }
        (None, Some(_)) => {
            return Err(FieldError::field(
                "rtc/prefix",
                "missing (rtc/delay is given)",
            ))
        }
        (Some(p), Some(d)) => {
            if !limits.rtc {
                return Err(FieldError::field(
                    "rtc/prefix",
                    "this server runs without real-time chunking (start it with --rtc inpaint|guided --rtc-horizon S)",
                ));
            }
            let prefix = f32_array(
                "rtc/prefix",
                p,
                &[a.chunk, a.action_dim],
                "chunk, action_dim",
            )?;
            let delay = int_scalar(
                "rtc/delay",
                d,
                0..=a.chunk as i128,
                "the delay d, in 0..=action.chunk",
            )?;
            Some((prefix, delay as i32))
        }
    };
    let seed = match get("seed") {
        None => 0,
        Some(f) => int_scalar("seed", f, 0..=u64::MAX as i128, "the noise seed")? as u64,
    };

    // The batch-1 arrays, VL rows padded to the plan length.
    let mut vl = vec![0.0f32; s_l * np * dvl];
    for l in 0..s_l {
        vl[l * np * dvl..][..n * dvl].copy_from_slice(&hidden[l * n * dvl..][..n * dvl]);
    }
    let mut padded_mask = vec![0u8; np];
    padded_mask[..n].copy_from_slice(&mask);
    let mut arrays = Arrays::new();
    let mut put = |name: &str, arr: Array| {
        arrays.insert(name.to_string(), arr);
    };
    put("vl.hidden", Array::f32(&[1, s_l, np, dvl], vl));
    put("vl.lengths", Array::i32(&[1], vec![length as i32]));
    put("vl.image_mask", Array::u8(&[1, np], padded_mask));
    put(
        "video.cond_latent",
        Array::f32(&[1, c, v.cond_frames, h, w], cond),
    );
    if let Some(x) = state {
        put("action.state", Array::f32(&[1, a.state_dim], x));
    }
    if let Some(x) = video_noise {
        put("video.noise", Array::f32(&[1, c, v.future_frames, h, w], x));
    }
    if let Some(x) = action_noise {
        put("action.noise", Array::f32(&[1, a.chunk, a.action_dim], x));
    }
    let text_len = text.as_ref().map_or(0, |t| t.0);
    if let Some((lt, t)) = text {
        put("text.context", Array::f32(&[1, lt, v.text_dim], t));
    }
    let has_rtc = rtc.is_some();
    if let Some((p, d)) = rtc {
        put("rtc.prefix", Array::f32(&[1, a.chunk, a.action_dim], p));
        put("rtc.delay", Array::i32(&[1], vec![d]));
    }
    let inputs = Inputs::from_arrays(cfg, &arrays, seed, "observation").map_err(|e| match e {
        Error::Tensor { name, message, .. } => FieldError::field(&name.replace('.', "/"), message),
        other => FieldError::message(other.to_string()),
    })?;
    Ok(Request {
        inputs,
        key: GroupKey {
            text_len,
            rtc: has_rtc,
        },
    })
}

/// The size in bytes of the largest valid observation (every array present,
/// float32, `vl_tokens` VL rows, `max_text_len` text rows), without msgpack
/// framing.
pub fn largest_observation_bytes(cfg: &Config, limits: &Limits) -> usize {
    let v = &cfg.video;
    let a = &cfg.action;
    let mut floats = cfg.vl.source_layers * limits.vl_tokens * cfg.vl.dim
        + cfg.cond_latent_len()
        + a.state_dim
        + cfg.future_latent_len()
        + cfg.chunk_len();
    if v.cross_attn {
        floats += limits.max_text_len * v.text_dim;
    }
    if limits.rtc {
        floats += cfg.chunk_len();
    }
    // The image mask as int64 and the scalars as int64.
    floats * 4 + limits.vl_tokens * 8 + 3 * 8
}

/// The observation keys with their shapes (-1: variable) and whether each is
/// required, for the metadata.
pub fn key_shapes(cfg: &Config, limits: &Limits) -> Vec<(&'static str, Vec<i64>, bool)> {
    let v = &cfg.video;
    let a = &cfg.action;
    let u = |x: usize| x as i64;
    let (c, h, w) = (u(v.latent_channels), u(v.latent_height), u(v.latent_width));
    let mut out = vec![
        (
            "vl/hidden",
            vec![u(cfg.vl.source_layers), -1, u(cfg.vl.dim)],
            true,
        ),
        ("vl/lengths", vec![], false),
        ("vl/image_mask", vec![-1], false),
        ("video/cond_latent", vec![c, u(v.cond_frames), h, w], true),
        ("action/state", vec![u(a.state_dim)], false),
        ("video/noise", vec![c, u(v.future_frames), h, w], false),
        ("action/noise", vec![u(a.chunk), u(a.action_dim)], false),
    ];
    if v.cross_attn {
        out.push(("text/context", vec![-1, u(v.text_dim)], true));
    }
    if limits.rtc {
        out.push(("rtc/prefix", vec![u(a.chunk), u(a.action_dim)], false));
        out.push(("rtc/delay", vec![], false));
    }
    out.push(("seed", vec![], false));
    out
}
