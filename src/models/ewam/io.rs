//! Inputs and outputs of a policy call as safetensors files (SPEC section 6).
//!
//! Inputs, batch B (`N` VL tokens per sample, padded; `Lt` text rows):
//!
//! ```text
//! vl.hidden          [B, source_layers, N, vl.dim]  f32  required
//! vl.lengths         [B]                            i32  optional: all N valid; each in 1..=N
//! vl.image_mask      [B, N]                         u8   optional: all text; values 0/1
//! video.cond_latent  [B, C, cond_frames, H, W]      f32  required
//! action.state       [B, state_dim]                 f32  optional: zeros
//! video.noise        [B, C, future_frames, H, W]    f32  optional: seeded
//! action.noise       [B, chunk, action_dim]         f32  optional: seeded
//! text.context       [B, Lt, text_dim]              f32  required iff video.cross_attn
//! rtc.prefix         [B, chunk, action_dim]         f32  optional, with rtc.delay
//! rtc.delay          [B]                            i32  each in 0..=chunk
//! ```
//!
//! Every f32 array must be finite; errors name the array. Unknown arrays are
//! rejected. Seeded noise: one continuous `SplitMix64(seed)` normal stream,
//! all of `video.noise` in C order (sample by sample), then all of
//! `action.noise`; an array given in the file replaces its part of the stream
//! (the other part keeps its position).
//!
//! Outputs: `action [B, chunk, action_dim]`, `video.future_latent
//! [B, C, future_frames, H, W]`, `phase [B]`, and when asked
//! `attention.allocation [B, steps, layers, 5]` with
//! `attention.allocation_queries [B, steps, layers, 4, 5]`, all f32.
//!
//! All writers are atomic (temporary file + rename).

use std::collections::BTreeMap;
use std::path::Path;

use ewam_kernels::rng::SplitMix64;

use super::call::Outputs;
use super::config::Config;
use crate::files::arrays::{read_arrays, write_arrays, Array, ArrayData, Arrays};
use crate::files::stfile;
use crate::{Error, Result};

/// RTC inputs of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct RtcInputs {
    /// `[B, chunk, action_dim]`: the previous chunk's actions, aligned to this chunk.
    pub prefix: Vec<f32>,
    /// `[B]`: delay d, in `0..=chunk`.
    pub delay: Vec<usize>,
}

/// Text-context rows of [`Inputs::synthetic`] on a cross-attention model.
pub const SYNTHETIC_TEXT_LEN: usize = 5;

/// The resolved inputs of one call (every optional array filled in).
#[derive(Debug, Clone, PartialEq)]
pub struct Inputs {
    pub batch: usize,
    /// N: VL tokens per sample (padded length).
    pub vl_tokens: usize,
    /// `[B, source_layers, N, vl.dim]`
    pub vl_hidden: Vec<f32>,
    /// `[B]`, each in `1..=N`.
    pub vl_lengths: Vec<usize>,
    /// `[B, N]`, 1 = image token.
    pub vl_image_mask: Vec<u8>,
    /// `[B, C, cond_frames, H, W]`
    pub cond_latent: Vec<f32>,
    /// `[B, state_dim]`
    pub state: Vec<f32>,
    /// `[B, C, future_frames, H, W]`
    pub video_noise: Vec<f32>,
    /// `[B, chunk, action_dim]`
    pub action_noise: Vec<f32>,
    /// Lt: text-context rows (0 without cross-attention).
    pub text_len: usize,
    /// `[B, Lt, text_dim]` (empty without cross-attention).
    pub text_context: Vec<f32>,
    pub rtc: Option<RtcInputs>,
}

/// The names of every input array.
pub const INPUT_NAMES: &[&str] = &[
    "vl.hidden",
    "vl.lengths",
    "vl.image_mask",
    "video.cond_latent",
    "action.state",
    "video.noise",
    "action.noise",
    "text.context",
    "rtc.prefix",
    "rtc.delay",
];

/// `video.cond_latent`'s shape `[B, C, cond_frames, H, W]`.
fn cond_shape(cfg: &Config, b: usize) -> [usize; 5] {
    let v = &cfg.video;
    [
        b,
        v.latent_channels,
        v.cond_frames,
        v.latent_height,
        v.latent_width,
    ]
}

/// Seeded noise for a batch: `(video.noise [B, C, F, H, W], action.noise
/// [B, chunk, action_dim])` from one continuous normal stream (decision 17).
pub fn seeded_noise(cfg: &Config, batch: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = SplitMix64::new(seed);
    let video = rng.normals(batch * cfg.future_latent_len());
    let action = rng.normals(batch * cfg.chunk_len());
    (video, action)
}

struct Checker<'a> {
    file: &'a str,
}

impl Checker<'_> {
    fn err(&self, name: &str, message: impl Into<String>) -> Error {
        Error::Tensor {
            file: self.file.into(),
            name: name.into(),
            message: message.into(),
        }
    }

    fn shape(&self, name: &str, a: &Array, want: &[usize], meaning: &str) -> Result<()> {
        if a.shape != want {
            return Err(self.err(
                name,
                format!("shape {:?}, expected {want:?} ({meaning})", a.shape),
            ));
        }
        Ok(())
    }

    fn f32<'b>(
        &self,
        name: &str,
        a: &'b Array,
        want: &[usize],
        meaning: &str,
    ) -> Result<&'b [f32]> {
        let ArrayData::F32(v) = &a.data else {
            return Err(self.err(name, format!("dtype {}, expected F32", a.data.dtype())));
        };
        self.shape(name, a, want, meaning)?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(self.err(
                name,
                format!("holds a non-finite value ({}) at flat index {i}", v[i]),
            ));
        }
        Ok(v)
    }

    fn i32<'b>(
        &self,
        name: &str,
        a: &'b Array,
        want: &[usize],
        meaning: &str,
    ) -> Result<&'b [i32]> {
        let ArrayData::I32(v) = &a.data else {
            return Err(self.err(name, format!("dtype {}, expected I32", a.data.dtype())));
        };
        self.shape(name, a, want, meaning)?;
        Ok(v)
    }

    fn u8<'b>(&self, name: &str, a: &'b Array, want: &[usize], meaning: &str) -> Result<&'b [u8]> {
        let ArrayData::U8(v) = &a.data else {
            return Err(self.err(name, format!("dtype {}, expected U8", a.data.dtype())));
        };
        self.shape(name, a, want, meaning)?;
        Ok(v)
    }

    /// Reject arrays that are not inputs (the first such, in name order).
    fn input_names(&self, arrays: &Arrays) -> Result<()> {
        for name in arrays.keys() {
            if !INPUT_NAMES.contains(&name.as_str()) {
                return Err(self.err(
                    name,
                    format!("not an input array; expected {}", INPUT_NAMES.join(", ")),
                ));
            }
        }
        Ok(())
    }

    /// The array `name`, which must be given.
    fn required<'b>(&self, arrays: &'b Arrays, name: &str) -> Result<&'b Array> {
        arrays
            .get(name)
            .ok_or_else(|| self.err(name, "missing (a required input)"))
    }
}

/// `vl.hidden`, which fixes B and N: `(B, N, [B, source_layers, N, vl.dim])`.
fn resolve_vl_hidden(
    ck: &Checker,
    cfg: &Config,
    arrays: &Arrays,
) -> Result<(usize, usize, Vec<f32>)> {
    let hidden = ck.required(arrays, "vl.hidden")?;
    if hidden.shape.len() != 4 || hidden.shape[0] == 0 || hidden.shape[2] == 0 {
        return Err(ck.err(
            "vl.hidden",
            format!(
                "shape {:?}, expected [B >= 1, source_layers = {}, N >= 1, vl.dim = {}]",
                hidden.shape, cfg.vl.source_layers, cfg.vl.dim
            ),
        ));
    }
    let b = hidden.shape[0];
    let n = hidden.shape[2];
    let vl_hidden = ck
        .f32(
            "vl.hidden",
            hidden,
            &[b, cfg.vl.source_layers, n, cfg.vl.dim],
            "B, source_layers, N, vl.dim",
        )?
        .to_vec();
    Ok((b, n, vl_hidden))
}

/// The VL part of the inputs: from the file, or from the front end.
struct VlPart {
    batch: usize,
    vl_tokens: usize,
    vl_hidden: Vec<f32>,
    vl_lengths: Vec<usize>,
    vl_image_mask: Vec<u8>,
}

/// `vl.lengths` `[B]`, each in `1..=N` (all N when not given).
fn resolve_vl_lengths(ck: &Checker, arrays: &Arrays, b: usize, n: usize) -> Result<Vec<usize>> {
    match arrays.get("vl.lengths") {
        None => Ok(vec![n; b]),
        Some(arr) => {
            let l = ck.i32("vl.lengths", arr, &[b], "B")?;
            if let Some((i, &x)) = l.iter().enumerate().find(|(_, &x)| x < 1 || x as usize > n) {
                return Err(ck.err(
                    "vl.lengths",
                    format!("sample {i} has length {x}, outside 1..={n} (N, the VL tokens of vl.hidden)"),
                ));
            }
            Ok(l.iter().map(|&x| x as usize).collect())
        }
    }
}

/// `vl.image_mask` `[B, N]` of 0s and 1s (all text when not given).
fn resolve_vl_image_mask(ck: &Checker, arrays: &Arrays, b: usize, n: usize) -> Result<Vec<u8>> {
    match arrays.get("vl.image_mask") {
        None => Ok(vec![0; b * n]),
        Some(arr) => {
            let m = ck.u8("vl.image_mask", arr, &[b, n], "B, N")?;
            if let Some(i) = m.iter().position(|&x| x > 1) {
                return Err(ck.err(
                    "vl.image_mask",
                    format!(
                        "value {} at flat index {i}; the mask holds 0 (text) or 1 (image)",
                        m[i]
                    ),
                ));
            }
            Ok(m.to_vec())
        }
    }
}

/// `(video.noise, action.noise)`: the arrays given, the rest from `seed`
/// ([`seeded_noise`], drawn only when one is missing).
fn resolve_noise(
    ck: &Checker,
    cfg: &Config,
    arrays: &Arrays,
    b: usize,
    seed: u64,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let v = &cfg.video;
    let a = &cfg.action;
    let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
    let given_video = match arrays.get("video.noise") {
        None => None,
        Some(arr) => Some(
            ck.f32(
                "video.noise",
                arr,
                &[b, c, v.future_frames, h, w],
                "B, C, future_frames, H, W",
            )?
            .to_vec(),
        ),
    };
    let given_action = match arrays.get("action.noise") {
        None => None,
        Some(arr) => Some(
            ck.f32(
                "action.noise",
                arr,
                &[b, a.chunk, a.action_dim],
                "B, chunk, action_dim",
            )?
            .to_vec(),
        ),
    };
    Ok(match (given_video, given_action) {
        (Some(vn), Some(an)) => (vn, an),
        (gv, ga) => {
            let (sv, sa) = seeded_noise(cfg, b, seed);
            (gv.unwrap_or(sv), ga.unwrap_or(sa))
        }
    })
}

/// `text.context`, required iff the model has cross-attention: `(Lt,
/// [B, Lt, text_dim])`, `(0, [])` without cross-attention.
fn resolve_text(
    ck: &Checker,
    cfg: &Config,
    arrays: &Arrays,
    b: usize,
) -> Result<(usize, Vec<f32>)> {
    let v = &cfg.video;
    match (v.cross_attn, arrays.get("text.context")) {
        (false, None) => Ok((0, Vec::new())),
        (false, Some(_)) => Err(ck.err(
            "text.context",
            "given, but the model has no cross-attention (video.cross_attn = false)",
        )),
        (true, None) => Err(ck.err(
            "text.context",
            "missing (required: the model has video.cross_attn = true)",
        )),
        (true, Some(arr)) => {
            if arr.shape.len() != 3 || arr.shape[1] == 0 {
                return Err(ck.err(
                    "text.context",
                    format!(
                        "shape {:?}, expected [B = {b}, Lt >= 1, text_dim = {}]",
                        arr.shape, v.text_dim
                    ),
                ));
            }
            let lt = arr.shape[1];
            let t = ck.f32("text.context", arr, &[b, lt, v.text_dim], "B, Lt, text_dim")?;
            Ok((lt, t.to_vec()))
        }
    }
}

/// `rtc.prefix` and `rtc.delay`, both or neither; each delay in `0..=chunk`.
fn resolve_rtc(ck: &Checker, cfg: &Config, arrays: &Arrays, b: usize) -> Result<Option<RtcInputs>> {
    let a = &cfg.action;
    match (arrays.get("rtc.prefix"), arrays.get("rtc.delay")) {
        (None, None) => Ok(None),
        (Some(_), None) => Err(ck.err("rtc.delay", "missing (rtc.prefix is given)")),
        (None, Some(_)) => Err(ck.err("rtc.prefix", "missing (rtc.delay is given)")),
        (Some(p), Some(d)) => {
            let prefix = ck
                .f32(
                    "rtc.prefix",
                    p,
                    &[b, a.chunk, a.action_dim],
                    "B, chunk, action_dim",
                )?
                .to_vec();
            let d = ck.i32("rtc.delay", d, &[b], "B")?;
            if let Some((i, &x)) = d
                .iter()
                .enumerate()
                .find(|(_, &x)| x < 0 || x as usize > a.chunk)
            {
                return Err(ck.err(
                    "rtc.delay",
                    format!(
                        "sample {i} has delay {x}, outside 0..={} (action.chunk)",
                        a.chunk
                    ),
                ));
            }
            Ok(Some(RtcInputs {
                prefix,
                delay: d.iter().map(|&x| x as usize).collect(),
            }))
        }
    }
}

impl Inputs {
    /// Read and resolve an inputs file for model `cfg` (noise from `seed`
    /// where the file has none).
    pub fn read(path: &Path, cfg: &Config, seed: u64) -> Result<Inputs> {
        let arrays = read_arrays(path)?;
        Self::from_arrays(cfg, &arrays, seed, &path.display().to_string())
    }

    /// Check and resolve named arrays (`file` names their origin in errors).
    pub fn from_arrays(cfg: &Config, arrays: &Arrays, seed: u64, file: &str) -> Result<Inputs> {
        let ck = Checker { file };
        ck.input_names(arrays)?;
        let (b, n, vl_hidden) = resolve_vl_hidden(&ck, cfg, arrays)?;
        let vl = VlPart {
            vl_lengths: resolve_vl_lengths(&ck, arrays, b, n)?,
            vl_image_mask: resolve_vl_image_mask(&ck, arrays, b, n)?,
            batch: b,
            vl_tokens: n,
            vl_hidden,
        };
        Self::with_vl(&ck, cfg, arrays, seed, vl)
    }

    /// Like [`Inputs::from_arrays`] for a call whose VL hidden states come
    /// from the engine's front end (Qwen3-VL): one image mask `[N]` per
    /// sample, as the prompt made it; `arrays` must hold no `vl.*` array.
    /// `vl_hidden` is left empty (the front end writes it on the device).
    /// With `cond_on_device` (a bundle, whose VAE encodes the camera image)
    /// `video.cond_latent` must be absent too; it is zeros here and the
    /// front end's copy replaces it on the device.
    pub fn from_arrays_front(
        cfg: &Config,
        arrays: &Arrays,
        seed: u64,
        file: &str,
        image_masks: &[Vec<u8>],
        cond_on_device: bool,
    ) -> Result<Inputs> {
        let ck = Checker { file };
        ck.input_names(arrays)?;
        if cond_on_device && arrays.contains_key("video.cond_latent") {
            return Err(ck.err(
                "video.cond_latent",
                "given, but the condition latent comes from the bundle's VAE encoding the \
                 camera image: leave it out of the inputs"
                    .to_string(),
            ));
        }
        if let Some(name) = arrays.keys().find(|k| k.starts_with("vl.")) {
            return Err(ck.err(
                name,
                "given, but the VL hidden states come from the front end (--vl/--bundle): \
                 leave vl.* out of the inputs"
                    .to_string(),
            ));
        }
        let n = image_masks.first().map_or(0, Vec::len);
        if n == 0 || image_masks.iter().any(|m| m.len() != n) {
            return Err(Error::arg(
                "inputs",
                "front end",
                format!(
                    "every sample needs the same VL token count >= 1, got {:?}",
                    image_masks.iter().map(Vec::len).collect::<Vec<_>>()
                ),
            ));
        }
        let vl = VlPart {
            batch: image_masks.len(),
            vl_tokens: n,
            vl_hidden: Vec::new(),
            vl_lengths: vec![n; image_masks.len()],
            vl_image_mask: image_masks.concat(),
        };
        if cond_on_device {
            // Zeros in the inputs; the front end's copy replaces them on the
            // device before the policy reads them.
            let mut a = arrays.clone();
            a.insert(
                "video.cond_latent".into(),
                Array::f32(
                    &cond_shape(cfg, vl.batch),
                    vec![0.0; vl.batch * cfg.cond_latent_len()],
                ),
            );
            return Self::with_vl(&ck, cfg, &a, seed, vl);
        }
        Self::with_vl(&ck, cfg, arrays, seed, vl)
    }

    /// The non-VL inputs, resolved beside the VL part.
    fn with_vl(
        ck: &Checker,
        cfg: &Config,
        arrays: &Arrays,
        seed: u64,
        vl: VlPart,
    ) -> Result<Inputs> {
        let v = &cfg.video;
        let a = &cfg.action;
        let VlPart {
            batch: b,
            vl_tokens: n,
            vl_hidden,
            vl_lengths,
            vl_image_mask,
        } = vl;

        let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
        let cond_latent = ck
            .f32(
                "video.cond_latent",
                ck.required(arrays, "video.cond_latent")?,
                &[b, c, v.cond_frames, h, w],
                "B, C, cond_frames, H, W",
            )?
            .to_vec();
        let state = match arrays.get("action.state") {
            None => vec![0.0; b * a.state_dim],
            Some(arr) => ck
                .f32("action.state", arr, &[b, a.state_dim], "B, state_dim")?
                .to_vec(),
        };
        let (video_noise, action_noise) = resolve_noise(ck, cfg, arrays, b, seed)?;
        let (text_len, text_context) = resolve_text(ck, cfg, arrays, b)?;
        let rtc = resolve_rtc(ck, cfg, arrays, b)?;

        Ok(Inputs {
            batch: b,
            vl_tokens: n,
            vl_hidden,
            vl_lengths,
            vl_image_mask,
            cond_latent,
            state,
            video_noise,
            action_noise,
            text_len,
            text_context,
            rtc,
        })
    }

    /// Every array, as an inputs file holds them (all optional ones explicit).
    pub fn to_arrays(&self, cfg: &Config) -> Arrays {
        let (b, n) = (self.batch, self.vl_tokens);
        let v = &cfg.video;
        let a = &cfg.action;
        let (c, h, w) = (v.latent_channels, v.latent_height, v.latent_width);
        let mut out = Arrays::new();
        let mut put = |name: &str, arr: Array| {
            out.insert(name.to_string(), arr);
        };
        put(
            "vl.hidden",
            Array::f32(
                &[b, cfg.vl.source_layers, n, cfg.vl.dim],
                self.vl_hidden.clone(),
            ),
        );
        put(
            "vl.lengths",
            Array::i32(&[b], self.vl_lengths.iter().map(|&x| x as i32).collect()),
        );
        put(
            "vl.image_mask",
            Array::u8(&[b, n], self.vl_image_mask.clone()),
        );
        put(
            "video.cond_latent",
            Array::f32(&[b, c, v.cond_frames, h, w], self.cond_latent.clone()),
        );
        put(
            "action.state",
            Array::f32(&[b, a.state_dim], self.state.clone()),
        );
        put(
            "video.noise",
            Array::f32(&[b, c, v.future_frames, h, w], self.video_noise.clone()),
        );
        put(
            "action.noise",
            Array::f32(&[b, a.chunk, a.action_dim], self.action_noise.clone()),
        );
        if v.cross_attn {
            put(
                "text.context",
                Array::f32(&[b, self.text_len, v.text_dim], self.text_context.clone()),
            );
        }
        if let Some(r) = &self.rtc {
            put(
                "rtc.prefix",
                Array::f32(&[b, a.chunk, a.action_dim], r.prefix.clone()),
            );
            put(
                "rtc.delay",
                Array::i32(&[b], r.delay.iter().map(|&x| x as i32).collect()),
            );
        }
        out
    }

    /// Write as an inputs file (atomically).
    pub fn write(&self, path: &Path, cfg: &Config) -> Result<()> {
        write_arrays(path, &self.to_arrays(cfg), &BTreeMap::new())
    }

    /// [`Inputs::synthetic`] for sizes from user input (`context` and the
    /// flags `--batch`, `--vl-tokens` name them): checked against
    /// [`crate::models::ewam::bounds`] before anything is allocated.
    pub fn try_synthetic(
        cfg: &Config,
        context: &str,
        batch: usize,
        vl_tokens: usize,
        seed: u64,
    ) -> Result<Inputs> {
        let text_len = if cfg.video.cross_attn {
            SYNTHETIC_TEXT_LEN
        } else {
            0
        };
        let shape = crate::models::ewam::bounds::Shape {
            batch: ("--batch", batch),
            vl_tokens: ("--vl-tokens", vl_tokens),
            text_len: ("text rows", text_len),
            steps: ("--steps", 1),
        };
        crate::models::ewam::bounds::check_shape(cfg, context, &shape)?;
        Ok(Self::synthetic(cfg, batch, vl_tokens, seed))
    }

    /// A synthetic observation (tests, demos, benchmarks): `batch` samples
    /// with `vl_tokens` padded VL tokens, of which sample i has
    /// `vl_tokens - (i % 3)` valid (at least 1), the first half image tokens;
    /// hidden states, latents, state and text are seeded normals; noise from
    /// `seed` as [`seeded_noise`].
    pub fn synthetic(cfg: &Config, batch: usize, vl_tokens: usize, seed: u64) -> Inputs {
        let (video_noise, action_noise) = seeded_noise(cfg, batch, seed);
        let mut rng = SplitMix64::new(seed ^ 0x5EED_0B5E_57A7_1011);
        let n = vl_tokens.max(1);
        let vl_lengths: Vec<usize> = (0..batch).map(|i| n.saturating_sub(i % 3).max(1)).collect();
        let mut vl_image_mask = vec![0u8; batch * n];
        for (s, &len) in vl_lengths.iter().enumerate() {
            for t in 0..len / 2 {
                vl_image_mask[s * n + t] = 1;
            }
        }
        let text_len = if cfg.video.cross_attn {
            SYNTHETIC_TEXT_LEN
        } else {
            0
        };
        Inputs {
            batch,
            vl_tokens: n,
            vl_hidden: rng.normals(batch * cfg.vl.source_layers * n * cfg.vl.dim),
            vl_lengths,
            vl_image_mask,
            cond_latent: rng.normals(batch * cfg.cond_latent_len()),
            state: rng.normals(batch * cfg.action.state_dim),
            video_noise,
            action_noise,
            text_len,
            text_context: rng.normals(batch * text_len * cfg.video.text_dim),
            rtc: None,
        }
    }

    /// Check that the arrays have the lengths model `cfg` implies (inputs
    /// resolved for one model and run on another are an error).
    /// An empty `vl_hidden` is accepted: a front end writes it on the device
    /// ([`Inputs::from_arrays_front`]).
    pub fn check(&self, cfg: &Config) -> Result<()> {
        let (b, n) = (self.batch, self.vl_tokens);
        let hidden = b * cfg.vl.source_layers * n * cfg.vl.dim;
        let mut want = vec![
            (
                "vl.hidden",
                self.vl_hidden.len(),
                if self.vl_hidden.is_empty() { 0 } else { hidden },
            ),
            ("vl.lengths", self.vl_lengths.len(), b),
            ("vl.image_mask", self.vl_image_mask.len(), b * n),
            (
                "video.cond_latent",
                self.cond_latent.len(),
                b * cfg.cond_latent_len(),
            ),
            ("action.state", self.state.len(), b * cfg.action.state_dim),
            (
                "video.noise",
                self.video_noise.len(),
                b * cfg.future_latent_len(),
            ),
            ("action.noise", self.action_noise.len(), b * cfg.chunk_len()),
            (
                "text.context",
                self.text_context.len(),
                b * self.text_len * cfg.video.text_dim,
            ),
        ];
        if let Some(r) = &self.rtc {
            want.push(("rtc.prefix", r.prefix.len(), b * cfg.chunk_len()));
            want.push(("rtc.delay", r.delay.len(), b));
        }
        let bad = |name: &str, m: String| Error::Tensor {
            file: "inputs".into(),
            name: name.into(),
            message: m,
        };
        for (name, got, expected) in want {
            if got != expected {
                return Err(bad(
                    name,
                    format!("{got} values, but this model needs {expected} for a batch of {b}"),
                ));
            }
        }
        if cfg.video.cross_attn && self.text_len == 0 {
            return Err(bad(
                "text.context",
                "missing (the model has cross-attention)".into(),
            ));
        }
        if b == 0 || n == 0 {
            return Err(bad("vl.hidden", "empty batch or no VL tokens".into()));
        }
        if let Some(i) = self.vl_lengths.iter().position(|&l| l == 0 || l > n) {
            return Err(bad("vl.lengths", format!("sample {i} outside 1..={n}")));
        }
        if let Some(r) = &self.rtc {
            if let Some(i) = r.delay.iter().position(|&d| d > cfg.action.chunk) {
                return Err(bad(
                    "rtc.delay",
                    format!("sample {i} outside 0..={}", cfg.action.chunk),
                ));
            }
        }
        Ok(())
    }

    /// One batch of the samples of `parts`, in order (the server's batching).
    /// All parts must have the same padded VL length and text rows, and
    /// either all or none carry RTC inputs; every sample keeps its own
    /// lengths, mask and noise.
    pub fn stack(parts: &[&Inputs]) -> Result<Inputs> {
        let Some(first) = parts.first() else {
            return Err(Error::Internal("stacking an empty batch".into()));
        };
        if let Some(p) = parts.iter().find(|p| {
            p.vl_tokens != first.vl_tokens
                || p.text_len != first.text_len
                || p.rtc.is_some() != first.rtc.is_some()
        }) {
            return Err(Error::Internal(format!(
                "stacking inputs of different layouts: VL {} / {}, text {} / {}, rtc {} / {}",
                first.vl_tokens,
                p.vl_tokens,
                first.text_len,
                p.text_len,
                first.rtc.is_some(),
                p.rtc.is_some()
            )));
        }
        let cat = |f: &dyn Fn(&Inputs) -> &[f32]| -> Vec<f32> {
            parts.iter().flat_map(|p| f(p).iter().copied()).collect()
        };
        let rtc = first.rtc.as_ref().map(|_| RtcInputs {
            prefix: parts
                .iter()
                .flat_map(|p| p.rtc.as_ref().map_or(&[][..], |r| &r.prefix[..]))
                .copied()
                .collect(),
            delay: parts
                .iter()
                .flat_map(|p| p.rtc.as_ref().map_or(&[][..], |r| &r.delay[..]))
                .copied()
                .collect(),
        });
        Ok(Inputs {
            batch: parts.iter().map(|p| p.batch).sum(),
            vl_tokens: first.vl_tokens,
            vl_hidden: cat(&|p| &p.vl_hidden),
            vl_lengths: parts
                .iter()
                .flat_map(|p| p.vl_lengths.iter().copied())
                .collect(),
            vl_image_mask: parts
                .iter()
                .flat_map(|p| p.vl_image_mask.iter().copied())
                .collect(),
            cond_latent: cat(&|p| &p.cond_latent),
            state: cat(&|p| &p.state),
            video_noise: cat(&|p| &p.video_noise),
            action_noise: cat(&|p| &p.action_noise),
            text_len: first.text_len,
            text_context: cat(&|p| &p.text_context),
            rtc,
        })
    }

    // ---- per-sample views ----

    /// `[source_layers, N, vl.dim]` of sample `b`.
    pub fn vl_hidden_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = cfg.vl.source_layers * self.vl_tokens * cfg.vl.dim;
        &self.vl_hidden[b * n..(b + 1) * n]
    }
    /// `[N]` of sample `b`.
    pub fn image_mask_of(&self, b: usize) -> &[u8] {
        &self.vl_image_mask[b * self.vl_tokens..(b + 1) * self.vl_tokens]
    }
    /// `[C, cond_frames, H, W]` of sample `b`.
    pub fn cond_latent_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = cfg.cond_latent_len();
        &self.cond_latent[b * n..(b + 1) * n]
    }
    /// `[state_dim]` of sample `b`.
    pub fn state_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = cfg.action.state_dim;
        &self.state[b * n..(b + 1) * n]
    }
    /// `[C, future_frames, H, W]` of sample `b`.
    pub fn video_noise_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = cfg.future_latent_len();
        &self.video_noise[b * n..(b + 1) * n]
    }
    /// `[chunk, action_dim]` of sample `b`.
    pub fn action_noise_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = cfg.chunk_len();
        &self.action_noise[b * n..(b + 1) * n]
    }
    /// `[Lt, text_dim]` of sample `b`.
    pub fn text_context_of(&self, cfg: &Config, b: usize) -> &[f32] {
        let n = self.text_len * cfg.video.text_dim;
        &self.text_context[b * n..(b + 1) * n]
    }
}

impl Outputs {
    /// The output arrays (SPEC section 6).
    pub fn to_arrays(&self, cfg: &Config) -> Arrays {
        let b = self.batch;
        let v = &cfg.video;
        let mut out = Arrays::new();
        out.insert(
            "action".into(),
            Array::f32(
                &[b, cfg.action.chunk, cfg.action.action_dim],
                self.action.clone(),
            ),
        );
        out.insert(
            "video.future_latent".into(),
            Array::f32(
                &[
                    b,
                    v.latent_channels,
                    v.future_frames,
                    v.latent_height,
                    v.latent_width,
                ],
                self.future_latent.clone(),
            ),
        );
        out.insert("phase".into(), Array::f32(&[b], self.phase.clone()));
        if let Some(alloc) = &self.allocation {
            out.insert(
                "attention.allocation".into(),
                Array::f32(&[b, self.steps, cfg.layers, 5], alloc.clone()),
            );
        }
        if let Some(alloc) = &self.allocation_queries {
            out.insert(
                "attention.allocation_queries".into(),
                Array::f32(&[b, self.steps, cfg.layers, 4, 5], alloc.clone()),
            );
        }
        if let (Some(st), Some(c)) = (&self.subtask, &cfg.subtask) {
            out.insert(
                "subtask.tokens".into(),
                Array::i32(&[b, c.max_tokens], st.tokens.clone()),
            );
            out.insert("subtask.length".into(), Array::i32(&[b], st.length.clone()));
        }
        out
    }

    /// Write the outputs file atomically (metadata `steps`).
    pub fn write(&self, path: &Path, cfg: &Config) -> Result<()> {
        let mut meta = BTreeMap::new();
        meta.insert("steps".to_string(), self.steps.to_string());
        write_arrays(path, &self.to_arrays(cfg), &meta)
    }
}

/// Metadata key of a K/V capture file's layout.
pub const CAPTURE_KEY: &str = "ewam.capture";

impl crate::models::ewam::call::KvData {
    /// Write the capture as safetensors: array `kv [blocks, steps, rows, ld]`,
    /// metadata `ewam.capture` (layout) and `ewam.config` (the model's config,
    /// checked on injection).
    pub fn write(&self, path: &Path, cfg: &Config) -> Result<()> {
        let slices = if self.per_step { self.steps } else { 1 };
        let blocks = self.capture.blocks();
        let mut arrays = Arrays::new();
        arrays.insert(
            "kv".into(),
            Array::f32(&[blocks, slices, self.rows, self.ld], self.data.clone()),
        );
        let layout = serde_json::json!({
            "source": self.capture.source.name(),
            "first_block": self.capture.first_block,
            "last_block": self.capture.last_block,
            "per_step": self.per_step,
            "steps": self.steps,
            "rows": self.rows,
            "ld": self.ld,
            "k_offset": self.k_offset,
        });
        let mut meta = BTreeMap::new();
        meta.insert(CAPTURE_KEY.to_string(), layout.to_string());
        meta.insert(
            crate::models::ewam::checkpoint::CONFIG_KEY.to_string(),
            cfg.to_json(),
        );
        write_arrays(path, &arrays, &meta)
    }

    /// Read a capture written by [`KvData::write`] for a model with config
    /// `cfg`; a file from another config is an error naming `--inject`.
    pub fn read(path: &Path, cfg: &Config) -> Result<crate::models::ewam::call::KvData> {
        use crate::models::ewam::call::{KvCapture, KvData, KvSource};
        let bad = |m: String| Error::arg("--inject", path.display().to_string(), m);
        let (_, header) = stfile::read_header(path)?;
        let layout = header.metadata.get(CAPTURE_KEY).ok_or_else(|| {
            bad(format!(
                "no `{CAPTURE_KEY}` metadata: not a K/V capture file"
            ))
        })?;
        let their = header
            .metadata
            .get(crate::models::ewam::checkpoint::CONFIG_KEY)
            .ok_or_else(|| bad("no model config in the capture's metadata".into()))?;
        match Config::from_json(their) {
            Ok(c) if c == *cfg => {}
            Ok(_) => return Err(bad("captured with a different model config".into())),
            Err(e) => return Err(bad(format!("unreadable model config: {e}"))),
        }
        let v: serde_json::Value =
            serde_json::from_str(layout).map_err(|e| bad(format!("bad `{CAPTURE_KEY}`: {e}")))?;
        let num = |k: &str| {
            v.get(k)
                .and_then(|x| x.as_u64())
                .map(|x| x as usize)
                .ok_or_else(|| bad(format!("`{CAPTURE_KEY}` lacks `{k}`")))
        };
        let source = v
            .get("source")
            .and_then(|s| s.as_str())
            .and_then(KvSource::parse)
            .ok_or_else(|| bad(format!("`{CAPTURE_KEY}` has no valid `source`")))?;
        let capture = KvCapture {
            source,
            first_block: num("first_block")?,
            last_block: num("last_block")?,
        };
        let per_step = v
            .get("per_step")
            .and_then(|x| x.as_bool())
            .ok_or_else(|| bad("no `per_step`".into()))?;
        let arrays = read_arrays(path)?;
        let data = arrays
            .get("kv")
            .and_then(|a| a.as_f32())
            .ok_or_else(|| bad("no f32 array `kv`".into()))?
            .to_vec();
        Ok(KvData {
            capture,
            per_step,
            steps: num("steps")?,
            rows: num("rows")?,
            ld: num("ld")?,
            k_offset: num("k_offset")?,
            data,
        })
    }
}
