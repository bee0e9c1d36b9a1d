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
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::pipeline::request::Hold;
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

/// Most bytes of decoded images the server holds at once over every
/// connection (parsed, queued or being computed): 1 GiB, about ten
/// observations of two 4096 x 4096 images. A request past it is refused
/// with a message to retry, before its pixels are copied.
pub const PIXEL_BUDGET_BYTES: u64 = 1 << 30;

/// The server's budget of decoded pixel bytes.
#[derive(Debug)]
pub struct PixelBudget {
    held: AtomicU64,
    max: u64,
}

/// `bytes` of a [`PixelBudget`], given back when dropped.
#[derive(Debug)]
struct Lease {
    budget: Arc<PixelBudget>,
    bytes: u64,
}

impl Drop for Lease {
    fn drop(&mut self) {
        self.budget.held.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

impl PixelBudget {
    pub fn new(max: u64) -> Arc<PixelBudget> {
        Arc::new(PixelBudget {
            held: AtomicU64::new(0),
            max,
        })
    }

    /// Bytes held now.
    pub fn held(&self) -> u64 {
        self.held.load(Ordering::Acquire)
    }

    /// A lease of `bytes`, or the bytes other requests hold when they do not
    /// leave room.
    fn reserve(self: &Arc<Self>, bytes: u64) -> Result<Hold, u64> {
        let mut held = self.held.load(Ordering::Acquire);
        loop {
            if held.saturating_add(bytes) > self.max {
                return Err(held);
            }
            match self.held.compare_exchange_weak(
                held,
                held + bytes,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => {
                    let lease = Lease {
                        budget: self.clone(),
                        bytes,
                    };
                    return Ok(Hold(Arc::new(lease)));
                }
                Err(now) => held = now,
            }
        }
    }
}

/// What the server's front end computes from pixels: the VL hidden states
/// (Qwen3-VL, `--vl` or `--bundle`) and, with a bundle, the condition latent
/// (the Wan2.2 VAE encoder's input is prepared here; see [`crate::pipeline::CondInput`]).
pub struct Pixels<'a> {
    pub vl: &'a VlEngine,
    /// The VAE's configuration and the canvas `(height, width)` it encodes
    /// (`--bundle` only).
    pub vae: Option<(&'a WanVaeConfig, (usize, usize))>,
    /// The budget of decoded pixels every pixel observation leases from.
    pub budget: &'a Arc<PixelBudget>,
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
fn image_array<'f>(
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
    let bytes: usize = arrays.iter().map(|(_, (_, _, d))| d.len()).sum();
    let hold = px.budget.reserve(bytes as u64).map_err(|held| {
        FieldError::field(
            IMAGE_KEYS[0],
            format!(
                "the server holds {held} bytes of other requests' images and its budget is {} \
                 bytes ({bytes} more would pass it): retry shortly",
                px.budget.max
            ),
        )
    })?;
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
    let mut request = FrontRequest::with_request(request, vae, images, prompt).map_err(|e| {
        let (h, w) = vae.map_or((0, 0), |v| v.1);
        FieldError::field(
            IMAGE_KEYS[0],
            format!("resizing to the VAE canvas {h} x {w}: {}", describe(e)),
        )
    })?;
    request.hold = Some(hold);
    Ok(request)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Leases add up to the budget, one past it is refused with what the
    /// others hold, and dropping a request (every clone of its hold) gives
    /// its bytes back.
    #[test]
    fn the_pixel_budget_is_leased_and_given_back() {
        let budget = PixelBudget::new(100);
        let a = budget.reserve(60).unwrap();
        let a2 = a.clone();
        let b = budget.reserve(40).unwrap();
        assert_eq!(budget.held(), 100);
        assert_eq!(budget.reserve(1).unwrap_err(), 100);
        drop(b);
        assert_eq!(budget.held(), 60);
        drop(a);
        assert_eq!(budget.held(), 60, "a clone still holds it");
        drop(a2);
        assert_eq!(budget.held(), 0);
        let threads: Vec<_> = (0..8)
            .map(|_| {
                let b = budget.clone();
                std::thread::spawn(move || (0..1000).filter(|_| b.reserve(30).is_ok()).count())
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(budget.held(), 0, "every lease came back");
    }
}
