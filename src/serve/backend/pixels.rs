//! Observations with pixels and an instruction (SPEC section 11, "Serving
//! with pixels"), for a server started with `--vl DIR`:
//!
//! ```text
//! observation/image        uint8 [H, W, 3]   the camera image (RGB, rows top to bottom)
//! observation/wrist_image  uint8 [H, W, 3]   optional: a second image, after the first in the prompt
//! prompt                   str               the instruction
//! ```
//!
//! instead of `vl/hidden` (with `vl/lengths`, `vl/image_mask`); the other
//! keys are the usual ones. The images and the instruction become a
//! [`VlRequest`] exactly as `ewam infer --vl DIR --image ... --prompt ...`
//! prepares them ([`VlEngine::prepare`]): the same token ids, image mask and
//! pixel values, so the same hidden states and actions.
//!
//! With a bundle (`ewam serve --bundle DIR`) the camera image also becomes
//! the condition latent: `observation/image` is resized to the bundle's
//! canvas (Catmull-Rom, [`resize_to`]; an image already at the canvas size
//! is used as is), mapped to [-1, 1] ([`image_from_rgb8`]) and encoded by the
//! Wan2.2 VAE on the device, exactly as `ewam vae encode --vae DIR/vae
//! --weights DIR/ewam.safetensors --image ...` does; `observation/wrist_image`
//! goes to Qwen3-VL only (SPEC section 11). This host-side part (resize,
//! [-1, 1]) runs at parse time, on the connection's thread.
//!
//! Checks, each a named error of its field: an image must be a uint8 array
//! `[H, W, 3]`, not empty, its data as long as its shape needs, at most
//! [`MAX_IMAGE_PIXELS`] pixels and of an aspect ratio Qwen3-VL accepts;
//! `prompt` must be a string of at most [`MAX_PROMPT_BYTES`] bytes; the
//! prompt's N tokens (text and image tokens) must fit the server's
//! `--vl-tokens`.

use crate::images::{Rgb8, MAX_IMAGE_PIXELS};
use crate::models::qwen3vl::engine::VlEngine;
use crate::models::wan_vae::config::WanVaeConfig;
use crate::pipeline::FrontRequest;
use crate::serve::wire::{text, Field, FieldError, Kind};
use crate::Error;

/// The image keys, in prompt order.
pub const IMAGE_KEYS: [&str; 2] = ["observation/image", "observation/wrist_image"];
/// The instruction's key.
pub const PROMPT_KEY: &str = "prompt";
/// Longest instruction accepted, in UTF-8 bytes (64 KiB).
pub const MAX_PROMPT_BYTES: usize = 64 * 1024;
/// Bytes the largest pixel observation adds to a message: both images at
/// [`MAX_IMAGE_PIXELS`] and the longest prompt.
pub const MAX_FRONT_BYTES: usize = IMAGE_KEYS.len() * MAX_IMAGE_PIXELS * 3 + MAX_PROMPT_BYTES;

/// What the server's front end computes from pixels: the VL hidden states
/// (Qwen3-VL, `--vl` or `--bundle`) and, with a bundle, the condition latent
/// (the Wan2.2 VAE encoder's input is prepared here; see [`crate::pipeline::CondInput`]).
pub struct Pixels<'a> {
    pub vl: &'a VlEngine,
    /// The VAE's configuration and the canvas `(height, width)` it encodes
    /// (`--bundle` only).
    pub vae: Option<(&'a WanVaeConfig, (usize, usize))>,
}

/// The error for pixel keys sent to a server without `--vl`.
pub fn no_front(key: &str) -> FieldError {
    FieldError::field(
        key,
        "this server has no VL front end: start it with --vl DIR (a Qwen3-VL checkpoint) to send \
         observation/image and prompt, or send the precomputed vl/hidden",
    )
}

/// An image field: a uint8 `[H, W, 3]` array (checked by [`Rgb8::check_hwc`];
/// its message names the problem: rank, channels, emptiness, size), its
/// pixels not yet copied: `(height, width, bytes)`.
pub fn image_array<'f>(
    name: &str,
    field: &'f Field<'_>,
) -> Result<(usize, usize, &'f [u8]), FieldError> {
    let want = "a uint8 array of shape [H, W, 3] (an RGB image)";
    let Field::Array(a) = field else {
        return Err(FieldError::field(
            name,
            format!("expected {want}, got {}", field.describe()),
        ));
    };
    if a.dtype.kind != Kind::U8 {
        return Err(FieldError::field(
            name,
            format!(
                "dtype {} ({}), expected {want} (send `.astype(np.uint8)` of 0..255 values)",
                a.dtype_str,
                a.dtype.kind.name()
            ),
        ));
    }
    let (h, w) = Rgb8::check_hwc(&a.shape, a.data.len())
        .map_err(|e| FieldError::field(name, describe(e)))?;
    Ok((h, w, a.data))
}

/// An image field as an [`Rgb8`] (see [`image_array`]).
pub fn image(name: &str, field: &Field<'_>) -> Result<Rgb8, FieldError> {
    let (h, w, data) = image_array(name, field)?;
    Rgb8::from_hwc(&[h, w, 3], data.to_vec()).map_err(|e| FieldError::field(name, describe(e)))
}

/// The front-end request of one observation's pixel fields: the images (in
/// [`IMAGE_KEYS`] order) and the prompt, prepared by `px.vl`; at most
/// `max_tokens` VL tokens. With `encode` (a bundle's server, no precomputed
/// `video/cond_latent`) the camera image is also prepared for the VAE.
pub fn front_request<'f, 'a: 'f>(
    px: &Pixels<'_>,
    max_tokens: usize,
    encode: bool,
    get: &dyn Fn(&str) -> Option<&'f Field<'a>>,
) -> Result<FrontRequest, FieldError> {
    let vl = px.vl;
    let Some(first) = get(IMAGE_KEYS[0]) else {
        let given = if get(IMAGE_KEYS[1]).is_some() {
            IMAGE_KEYS[1]
        } else {
            PROMPT_KEY
        };
        return Err(FieldError::field(
            IMAGE_KEYS[0],
            format!("missing ({given} is given: the front end reads the camera image and the instruction)"),
        ));
    };
    let mut arrays = vec![(IMAGE_KEYS[0], image_array(IMAGE_KEYS[0], first)?)];
    if let Some(f) = get(IMAGE_KEYS[1]) {
        arrays.push((IMAGE_KEYS[1], image_array(IMAGE_KEYS[1], f)?));
    }
    let prompt = get(PROMPT_KEY).ok_or_else(|| {
        FieldError::field(
            PROMPT_KEY,
            "missing (the instruction, a string, is required with observation/image)",
        )
    })?;
    let prompt = text(PROMPT_KEY, prompt, "the instruction")?;
    if prompt.len() > MAX_PROMPT_BYTES {
        return Err(FieldError::field(
            PROMPT_KEY,
            format!(
                "{} bytes, over the limit of {MAX_PROMPT_BYTES} bytes",
                prompt.len()
            ),
        ));
    }
    // The sizes' checks and the image tokens from the resize rule alone,
    // before any pixel is copied or resized: an image whose tokens cannot
    // fit costs no preprocessing.
    let mut image_tokens = 0;
    for (key, (h, w, _)) in &arrays {
        let n = vl
            .image
            .image_tokens(*h, *w)
            .map_err(|e| FieldError::field(key, describe(e)))?;
        image_tokens += n;
        if image_tokens > max_tokens {
            return Err(FieldError::field(
                key,
                format!(
                    "{w} x {h} resizes to {image_tokens} image tokens, more than the \
                     {max_tokens} VL tokens this server accepts (send a smaller image, or \
                     start the server with a larger --vl-tokens)"
                ),
            ));
        }
    }
    let images = arrays
        .iter()
        .map(|(key, (h, w, data))| {
            Rgb8::from_hwc(&[*h, *w, 3], data.to_vec())
                .map_err(|e| FieldError::field(key, describe(e)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let request = vl.prepare(&images, prompt).map_err(|e| {
        let key = match &e {
            Error::Argument { context, .. } if context.contains("prompt") => PROMPT_KEY,
            _ => IMAGE_KEYS[0],
        };
        FieldError::field(key, describe(e))
    })?;
    let n = request.prompt.ids.len();
    if n > max_tokens {
        let image_tokens = request.prompt.image_mask.iter().filter(|&&m| m).count();
        return Err(FieldError::field(
            PROMPT_KEY,
            format!(
                "with the image(s), {n} VL tokens ({} text + {image_tokens} image tokens), more \
                 than the {max_tokens} this server accepts (start it with a larger --vl-tokens)",
                n - image_tokens
            ),
        ));
    }
    let vae = px.vae.filter(|_| encode);
    FrontRequest::with_request(request, vae, images, prompt).map_err(|e| {
        let (h, w) = vae.map_or((0, 0), |v| v.1);
        FieldError::field(
            IMAGE_KEYS[0],
            format!("resizing to the VAE canvas {h} x {w}: {}", describe(e)),
        )
    })
}

/// An engine error as a field message: an argument error's argument and
/// message, else the whole error.
fn describe(e: Error) -> String {
    match e {
        Error::Argument {
            argument, message, ..
        } => format!("{argument} {message}"),
        other => other.to_string(),
    }
}
