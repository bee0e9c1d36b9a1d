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
//! action/state       [state_dim]                 float            optional: zeros (openpi's name observation/state also accepted)
//! video/noise        [C, future_frames, H, W]    float            optional: from `seed`
//! action/noise       [chunk, action_dim]         float            optional: from `seed`
//! text/context       [Lt, text_dim]              float            required iff video.cross_attn
//! rtc/prefix         [chunk, action_dim]         float            optional, with rtc/delay (server started with --rtc)
//! rtc/delay          []                          integer          in 0..=chunk
//! seed               []                          integer          optional: 0; in 0..2^64
//! attention_allocation []                        bool|integer     optional: false; 1/true adds
//!                                                                  the attention allocation to the reply
//! ```
//!
//! With a VL front end (`ewam serve --vl DIR`) the VL keys may instead be
//! pixels and an instruction (see [`super::pixels`]):
//!
//! ```text
//! observation/image        [H, W, 3]  uint8  the camera image
//! observation/wrist_image  [H, W, 3]  uint8  optional: a second image for Qwen3-VL
//! prompt                   str               the instruction
//! ```
//!
//! One message carries either `vl/*` or the pixel keys, never both; without
//! `--vl` the pixel keys are an error saying so.
//!
//! With a bundle (`ewam serve --bundle DIR`) a pixel observation's
//! `video/cond_latent` is optional: without it the bundle's VAE encodes
//! `observation/image` on the device; with it (precomputed, SPEC section 11:
//! "the precomputed keys of section 10 still work") the given latent is used
//! and the VAE skipped for that observation. The two kinds batch apart
//! ([`GroupKey::cond_on_device`]).
//!
//! Integer scalars may be plain msgpack integers, NumPy scalars or 0-d
//! arrays. Noise not given is drawn from `seed` with SPEC's generator exactly
//! as for a call on this observation alone (batch 1), so batching never
//! changes it.

use super::pixels::{self, Pixels, IMAGE_KEYS, PROMPT_KEY};
use crate::files::arrays::{Array, Arrays};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::Config;
use crate::pipeline::FrontRequest;
use crate::serve::wire::{
    decode_observation, f32_array, int_scalar, mask_array, Field, FieldError, Scalar,
};
use crate::Error;

/// Observation keys and the SPEC input name each carries (`seed` has none).
pub const KEYS: &[(&str, &str)] = &[
    ("vl/hidden", "vl.hidden"),
    ("vl/lengths", "vl.lengths"),
    ("vl/image_mask", "vl.image_mask"),
    ("video/cond_latent", "video.cond_latent"),
    ("action/state", "action.state"),
    ("observation/state", "action.state"),
    ("video/noise", "video.noise"),
    ("action/noise", "action.noise"),
    ("text/context", "text.context"),
    ("rtc/prefix", "rtc.prefix"),
    ("rtc/delay", "rtc.delay"),
    ("seed", ""),
    ("attention_allocation", ""),
    ("observation/image", ""),
    ("observation/wrist_image", ""),
    ("prompt", ""),
];

/// The keys of the precomputed VL stream (SPEC section 10).
const VL_KEYS: [&str; 3] = ["vl/hidden", "vl/lengths", "vl/image_mask"];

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

/// Requests that may share one forward pass: same VL rows and source, same
/// text rows, same RTC use. Precomputed `vl/hidden` is padded to the plan's
/// `--vl-tokens`, so all such requests share `vl_tokens`; a front-end
/// request has the N rows of its prompt (the policy's inputs are stacked),
/// so front-end requests batch with those of the same N only.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct GroupKey {
    pub text_len: usize,
    pub rtc: bool,
    pub vl_tokens: usize,
    /// The VL hidden states come from the front end (pixels and a prompt).
    pub front: bool,
    /// The condition latent comes from the bundle's VAE (on the device).
    pub cond_on_device: bool,
}

/// One parsed request.
#[derive(Debug, Clone)]
pub struct Request {
    /// Batch 1, noise resolved; `vl_tokens` = the plan's (precomputed VL,
    /// padded) or the prompt's N (front end: `vl_hidden` empty).
    pub inputs: Inputs,
    pub key: GroupKey,
    /// The front end's work (pixel observations only).
    pub front: Option<FrontRequest>,
    /// Reply with `attention/allocation` and `attention/allocation_queries`.
    pub telemetry: bool,
}

/// Parse and check one observation message (a server without a front end).
pub fn parse(cfg: &Config, limits: &Limits, bytes: &[u8]) -> Result<Request, FieldError> {
    parse_with(cfg, limits, None, bytes)
}

/// Parse and check one observation message; pixel observations need
/// `engine`, the server's front end.
pub fn parse_with(
    cfg: &Config,
    limits: &Limits,
    engine: Option<&Pixels<'_>>,
    bytes: &[u8],
) -> Result<Request, FieldError> {
    let fields = decode_observation(bytes, KEYS.len())?;
    let fields = Fields(&fields);
    fields.check_keys()?;
    let front = front_fields(limits, engine, &fields)?;
    let vl = match front {
        Some(_) => None,
        None if engine.is_some() && fields.get("vl/hidden").is_none() => {
            return Err(FieldError::field(
                IMAGE_KEYS[0],
                "missing: send the camera image and a prompt (this server computes the VL \
                 stream, --vl), or the precomputed vl/hidden",
            ))
        }
        None => Some(vl_fields(cfg, limits, &fields)?),
    };
    let cond_on_device = front.as_ref().is_some_and(|f| f.cond.is_some());
    let streams = stream_fields(cfg, &fields, cond_on_device)?;
    let text = text_field(cfg, limits, &fields)?;
    let rtc = rtc_fields(cfg, limits, &fields)?;
    let seed = match fields.get("seed") {
        None => 0,
        Some(f) => int_scalar("seed", f, 0..=u64::MAX as i128, "the noise seed")? as u64,
    };
    let telemetry = match fields.get("attention_allocation") {
        None => false,
        Some(Field::Scalar(Scalar::Bool(b), None)) => *b,
        Some(f) => {
            let meaning = "1 or true: reply with the attention allocation";
            int_scalar("attention_allocation", f, 0..=1, meaning)? == 1
        }
    };

    let key = GroupKey {
        text_len: text.as_ref().map_or(0, |t| t.0),
        rtc: rtc.is_some(),
        vl_tokens: front
            .as_ref()
            .map_or(limits.vl_tokens, FrontRequest::tokens),
        front: front.is_some(),
        cond_on_device,
    };
    let arrays = batch_arrays(cfg, limits.vl_tokens, vl, streams, text, rtc);
    let inputs = match &front {
        None => Inputs::from_arrays(cfg, &arrays, seed, "observation"),
        Some(f) => {
            let masks = [f.image_mask()];
            Inputs::from_arrays_front(cfg, &arrays, seed, "observation", &masks, cond_on_device)
        }
    }
    .map_err(|e| match e {
        Error::Tensor { name, message, .. } => FieldError::field(&name.replace('.', "/"), message),
        other => FieldError::message(other.to_string()),
    })?;
    Ok(Request {
        inputs,
        key,
        front,
        telemetry,
    })
}

/// The front-end request of a pixel observation (`None` for one with the
/// precomputed VL stream): the pixel keys need the front end and exclude
/// the `vl/*` keys.
fn front_fields(
    limits: &Limits,
    px: Option<&Pixels<'_>>,
    fields: &Fields,
) -> Result<Option<FrontRequest>, FieldError> {
    let pixel_keys = IMAGE_KEYS.iter().chain([&PROMPT_KEY]);
    let Some(given) = pixel_keys.copied().find(|k| fields.get(k).is_some()) else {
        return Ok(None);
    };
    if let Some(v) = VL_KEYS.iter().find(|k| fields.get(k).is_some()) {
        return Err(FieldError::field(
            given,
            format!(
                "given together with `{v}`: send either the precomputed VL stream (vl/hidden, \
                 vl/lengths, vl/image_mask) or pixels and an instruction (observation/image, \
                 observation/wrist_image, prompt), not both"
            ),
        ));
    }
    let Some(px) = px else {
        return Err(pixels::no_front(given));
    };
    let get = |k: &str| fields.get(k);
    // A bundle's VAE encodes the camera image unless the observation
    // carries its precomputed condition latent.
    let encode = px.vae.is_some() && fields.get("video/cond_latent").is_none();
    pixels::front_request(px, limits.vl_tokens, encode, &get).map(Some)
}

/// The decoded fields of one message, looked up by key.
struct Fields<'f, 'a>(&'f [(String, Field<'a>)]);

impl<'f, 'a> Fields<'f, 'a> {
    /// Reject a key that is not in [`KEYS`] (the first such, in message order).
    fn check_keys(&self) -> Result<(), FieldError> {
        for (name, _) in self.0 {
            if !KEYS.iter().any(|(k, _)| k == name) {
                let keys: Vec<&str> = KEYS.iter().map(|(k, _)| *k).collect();
                return Err(FieldError::field(
                    name,
                    format!("not an observation key; expected {}", keys.join(", ")),
                ));
            }
        }
        Ok(())
    }

    fn get(&self, name: &str) -> Option<&'f Field<'a>> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, f)| f)
    }

    fn required(&self, name: &str) -> Result<&'f Field<'a>, FieldError> {
        self.get(name)
            .ok_or_else(|| FieldError::field(name, "missing (a required input)"))
    }

    /// An optional float array of exactly `shape`.
    fn optional_f32(
        &self,
        name: &str,
        shape: &[usize],
        meaning: &str,
    ) -> Result<Option<Vec<f32>>, FieldError> {
        self.get(name)
            .map(|f| f32_array(name, f, shape, meaning))
            .transpose()
    }
}

/// The VL fields of one observation, before padding.
struct VlFields {
    /// n: the rows of `vl/hidden`, at most the plan's VL tokens.
    n: usize,
    /// `[source_layers, n, vl.dim]`
    hidden: Vec<f32>,
    /// `vl/lengths` (n when not given).
    length: usize,
    /// `[n]` (all text when not given).
    mask: Vec<u8>,
}

/// Check `vl/hidden` (which fixes n), `vl/lengths` and `vl/image_mask`.
fn vl_fields(cfg: &Config, limits: &Limits, fields: &Fields) -> Result<VlFields, FieldError> {
    let (s_l, dvl, np) = (cfg.vl.source_layers, cfg.vl.dim, limits.vl_tokens);

    // vl/hidden fixes n, the sample's VL rows.
    let hidden = fields.required("vl/hidden")?;
    let n = match hidden {
        Field::Array(arr) if arr.shape.len() == 3 && arr.shape[0] == s_l && arr.shape[2] == dvl => {
            arr.shape[1]
        }
        _ => 0,
    };
    let meaning = format!("source_layers, VL tokens n with 1 <= n <= {np}, vl.dim");
    if n == 0 {
        // The shape does not fix n: name it, not a stand-in value.
        return Err(FieldError::field(
            "vl/hidden",
            format!(
                "expected a float32 array of shape [{s_l}, n, {dvl}] ({meaning}), got {}",
                hidden.describe()
            ),
        ));
    }
    if n > np {
        return Err(FieldError::field(
            "vl/hidden",
            format!(
                "{n} VL tokens, more than the {np} this server pads every observation to (start it with a larger --vl-tokens)"
            ),
        ));
    }
    let hidden = f32_array("vl/hidden", hidden, &[s_l, n, dvl], &meaning)?;

    let length = match fields.get("vl/lengths") {
        None => n,
        Some(f) => int_scalar(
            "vl/lengths",
            f,
            1..=n as i128,
            &format!("valid VL tokens, at most the n = {n} rows of vl/hidden"),
        )? as usize,
    };
    let mask = match fields.get("vl/image_mask") {
        None => vec![0u8; n],
        Some(f) => mask_array("vl/image_mask", f, &[n], "n, the VL tokens of vl/hidden")?,
    };
    Ok(VlFields {
        n,
        hidden,
        length,
        mask,
    })
}

/// The video and action streams' own fields of one observation.
struct StreamFields {
    /// `[C, cond_frames, H, W]` (`None`: the bundle's VAE computes it)
    cond: Option<Vec<f32>>,
    /// `[state_dim]`
    state: Option<Vec<f32>>,
    /// `[C, future_frames, H, W]`
    video_noise: Option<Vec<f32>>,
    /// `[chunk, action_dim]`
    action_noise: Option<Vec<f32>>,
}

/// Check `video/cond_latent` (absent when `cond_on_device`), `action/state`,
/// `video/noise` and `action/noise`.
fn stream_fields(
    cfg: &Config,
    fields: &Fields,
    cond_on_device: bool,
) -> Result<StreamFields, FieldError> {
    let v = &cfg.video;
    let a = &cfg.action;
    let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
    let cond = if cond_on_device {
        None
    } else {
        Some(f32_array(
            "video/cond_latent",
            fields.required("video/cond_latent")?,
            &[c, v.cond_frames, h, w],
            "C, cond_frames, H, W",
        )?)
    };
    let state_key = match (fields.get("action/state"), fields.get("observation/state")) {
        (Some(_), Some(_)) => {
            return Err(FieldError::field(
                "observation/state",
                "given with `action/state` (the same input under its openpi name): send one",
            ))
        }
        (None, Some(_)) => "observation/state",
        _ => "action/state",
    };
    let state = fields.optional_f32(state_key, &[a.state_dim], "state_dim")?;
    let video_noise = fields.optional_f32(
        "video/noise",
        &[c, v.future_frames, h, w],
        "C, future_frames, H, W",
    )?;
    let action_noise = fields.optional_f32(
        "action/noise",
        &[a.chunk, a.action_dim],
        "chunk, action_dim",
    )?;
    Ok(StreamFields {
        cond,
        state,
        video_noise,
        action_noise,
    })
}

/// Check `text/context` against the model's cross-attention and the
/// server's `--max-text-len`: `(Lt, [Lt, text_dim])`, or `None` without
/// cross-attention.
fn text_field(
    cfg: &Config,
    limits: &Limits,
    fields: &Fields,
) -> Result<Option<(usize, Vec<f32>)>, FieldError> {
    let v = &cfg.video;
    match (v.cross_attn, fields.get("text/context")) {
        (false, None) => Ok(None),
        (false, Some(_)) => Err(FieldError::field(
            "text/context",
            "given, but the model has no cross-attention (video.cross_attn = false)",
        )),
        (true, None) => Err(FieldError::field(
            "text/context",
            "missing (required: the model has video.cross_attn = true)",
        )),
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
            Ok(Some((lt, t)))
        }
    }
}

/// Check `rtc/prefix` and `rtc/delay` (both or neither, and only when the
/// server runs real-time chunking): `(prefix [chunk, action_dim], delay)`.
fn rtc_fields(
    cfg: &Config,
    limits: &Limits,
    fields: &Fields,
) -> Result<Option<(Vec<f32>, i32)>, FieldError> {
    let a = &cfg.action;
    match (fields.get("rtc/prefix"), fields.get("rtc/delay")) {
        (None, None) => Ok(None),
        (Some(_), None) => Err(FieldError::field(
            "rtc/delay",
            "missing (rtc/prefix is given)",
        )),
        (None, Some(_)) => Err(FieldError::field(
            "rtc/prefix",
            "missing (rtc/delay is given)",
        )),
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
            Ok(Some((prefix, delay as i32)))
        }
    }
}

/// The batch-1 input arrays of the checked fields, VL rows padded to the
/// plan length `np` (no `vl.*` arrays for a front-end request, `vl` = `None`).
fn batch_arrays(
    cfg: &Config,
    np: usize,
    vl: Option<VlFields>,
    streams: StreamFields,
    text: Option<(usize, Vec<f32>)>,
    rtc: Option<(Vec<f32>, i32)>,
) -> Arrays {
    let v = &cfg.video;
    let a = &cfg.action;
    let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
    let mut arrays = match vl {
        Some(vl) => padded_vl(cfg, np, vl),
        None => Arrays::new(),
    };
    let mut put = |name: &str, arr: Array| {
        arrays.insert(name.to_string(), arr);
    };
    if let Some(x) = streams.cond {
        put(
            "video.cond_latent",
            Array::f32(&[1, c, v.cond_frames, h, w], x),
        );
    }
    if let Some(x) = streams.state {
        put("action.state", Array::f32(&[1, a.state_dim], x));
    }
    if let Some(x) = streams.video_noise {
        put("video.noise", Array::f32(&[1, c, v.future_frames, h, w], x));
    }
    if let Some(x) = streams.action_noise {
        put("action.noise", Array::f32(&[1, a.chunk, a.action_dim], x));
    }
    if let Some((lt, t)) = text {
        put("text.context", Array::f32(&[1, lt, v.text_dim], t));
    }
    if let Some((p, d)) = rtc {
        put("rtc.prefix", Array::f32(&[1, a.chunk, a.action_dim], p));
        put("rtc.delay", Array::i32(&[1], vec![d]));
    }
    arrays
}

/// `vl.hidden`, `vl.lengths` and `vl.image_mask` of one sample, its rows
/// padded to the plan length `np`.
fn padded_vl(cfg: &Config, np: usize, vl: VlFields) -> Arrays {
    let (s_l, dvl, n) = (cfg.vl.source_layers, cfg.vl.dim, vl.n);
    let mut padded = vec![0.0f32; s_l * np * dvl];
    for l in 0..s_l {
        padded[l * np * dvl..][..n * dvl].copy_from_slice(&vl.hidden[l * n * dvl..][..n * dvl]);
    }
    let mut padded_mask = vec![0u8; np];
    padded_mask[..n].copy_from_slice(&vl.mask);
    let mut arrays = Arrays::new();
    arrays.insert("vl.hidden".into(), Array::f32(&[1, s_l, np, dvl], padded));
    let lengths = Array::i32(&[1], vec![vl.length as i32]);
    arrays.insert("vl.lengths".into(), lengths);
    arrays.insert("vl.image_mask".into(), Array::u8(&[1, np], padded_mask));
    arrays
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
/// required, for the metadata. With a front end (`front`), `vl/hidden` is
/// optional (pixels and a prompt may replace it) and the pixel keys are
/// listed (`prompt` with shape `[]`: a string); with a bundle's VAE
/// (`vae`), `video/cond_latent` is optional too.
pub fn key_shapes(
    cfg: &Config,
    limits: &Limits,
    front: bool,
    vae: bool,
) -> Vec<(&'static str, Vec<i64>, bool)> {
    let v = &cfg.video;
    let a = &cfg.action;
    let u = |x: usize| x as i64;
    let (c, h, w) = (u(v.latent_channels), u(v.latent_height), u(v.latent_width));
    let mut out = vec![
        (
            "vl/hidden",
            vec![u(cfg.vl.source_layers), -1, u(cfg.vl.dim)],
            !front,
        ),
        ("vl/lengths", vec![], false),
        ("vl/image_mask", vec![-1], false),
        ("video/cond_latent", vec![c, u(v.cond_frames), h, w], !vae),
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
    if front {
        out.push((IMAGE_KEYS[0], vec![-1, -1, 3], false));
        out.push((IMAGE_KEYS[1], vec![-1, -1, 3], false));
        out.push((PROMPT_KEY, vec![], false));
    }
    out
}
