//! Images before any model sees them: 8-bit RGB pixels ([`Rgb8`], decoded
//! from PNG or JPEG and bounded by [`MAX_IMAGE_PIXELS`]), the engine's one
//! resize filter ([`resize_to`]), the VAE's canvas ([`canvas_image`]) and
//! the synthetic pictures of the demo, the benches and the server's warm-up
//! ([`camera_image`], [`gradient_image`]).

pub mod jpeg;

use std::io::Cursor;
use std::path::Path;

use crate::models::wan_vae::config::WanVaeConfig;
use crate::models::wan_vae::reference::{image_from_rgb8, Feature};
use crate::{Error, Result};

/// The most pixels (width x height) an image may have before decoding or
/// preprocessing: 2^24 = 4096 x 4096, Qwen3-VL-2B's `max_pixels`
/// (`size.longest_edge`). Larger images are refused, not resized.
pub const MAX_IMAGE_PIXELS: usize = 1 << 24;

/// The largest image file read (256 MiB: a 4096 x 4096 RGB PNG stored
/// uncompressed is 48 MiB).
pub const MAX_IMAGE_FILE_BYTES: u64 = 256 << 20;

/// An 8-bit RGB image, rows top to bottom, pixels interleaved (`[H, W, 3]`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl Rgb8 {
    /// Wrap `data` (`[height, width, 3]`), checking that it is not empty, not
    /// over [`MAX_IMAGE_PIXELS`] and holds exactly `height * width * 3` bytes.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self> {
        Self::from_hwc(&[height, width, 3], data)
    }

    /// From a raw `u8 [H, W, 3]` array (the server's `observation/image`).
    pub fn from_hwc(shape: &[usize], data: Vec<u8>) -> Result<Self> {
        let (height, width) = Self::check_hwc(shape, data.len())?;
        Ok(Rgb8 {
            width,
            height,
            data,
        })
    }

    /// The checks of [`Rgb8::from_hwc`] on a shape and a byte count, before
    /// anything is copied: `(height, width)`.
    pub fn check_hwc(shape: &[usize], bytes: usize) -> Result<(usize, usize)> {
        let bad = |arg: &str, msg: String| Err(Error::arg("image", arg, msg));
        if shape.len() != 3 {
            return bad("shape", format!("is {shape:?}, expected [H, W, 3]"));
        }
        let (height, width, channels) = (shape[0], shape[1], shape[2]);
        if channels != 3 {
            return bad(
                "shape",
                format!("{shape:?} has {channels} channels, expected 3 (RGB)"),
            );
        }
        if height == 0 || width == 0 {
            return bad("shape", format!("{shape:?} is empty"));
        }
        check_pixels(width, height)?;
        let need = height * width * 3;
        if bytes != need {
            return bad(
                "data",
                format!("holds {bytes} bytes, shape {shape:?} needs {need}"),
            );
        }
        Ok((height, width))
    }

    /// Decode a PNG or JPEG file (grey and alpha images are converted to
    /// RGB, alpha dropped; 16-bit samples are scaled to 8 bits).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = crate::files::input::read_capped(path, MAX_IMAGE_FILE_BYTES)?;
        Self::from_bytes(&bytes, path)
    }

    /// Decode PNG or JPEG bytes; `name` is what errors call them.
    pub fn from_bytes(bytes: &[u8], name: impl AsRef<Path>) -> Result<Self> {
        let path = name.as_ref().to_path_buf();
        let fail = |message: String| Error::File {
            path: path.clone(),
            message,
        };
        if bytes.is_empty() {
            return Err(fail("empty image data".into()));
        }
        let reader = || {
            image::ImageReader::new(Cursor::new(bytes))
                .with_guessed_format()
                .map_err(|e| fail(format!("reading the image format: {e}")))
        };
        if reader()?.format() == Some(image::ImageFormat::Jpeg) {
            jpeg::check(bytes).map_err(&fail)?;
        }
        let (w, h) = reader()?
            .into_dimensions()
            .map_err(|e| fail(format!("not a readable PNG or JPEG image: {e}")))?;
        check_pixels(w as usize, h as usize).map_err(|e| fail(e.to_string()))?;
        let mut r = reader()?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(w);
        limits.max_image_height = Some(h);
        r.limits(limits);
        let img = r
            .decode()
            .map_err(|e| fail(format!("decoding the image: {e}")))?
            .to_rgb8();
        let (width, height) = (img.width() as usize, img.height() as usize);
        Self::new(width, height, img.into_raw()).map_err(|e| fail(e.to_string()))
    }
}

/// `width * height` within [`MAX_IMAGE_PIXELS`].
fn check_pixels(width: usize, height: usize) -> Result<()> {
    match width.checked_mul(height) {
        Some(n) if n <= MAX_IMAGE_PIXELS => Ok(()),
        _ => Err(Error::arg(
            "image",
            "size",
            format!(
                "{width} x {height} pixels is over the limit MAX_IMAGE_PIXELS = {MAX_IMAGE_PIXELS}"
            ),
        )),
    }
}

/// `img` resized to `h x w` with the Catmull-Rom (bicubic) filter (the
/// engine's one resize filter: Qwen3-VL's and the VAE canvas's).
pub fn resize_to(img: &Rgb8, h: usize, w: usize) -> Result<Rgb8> {
    check_pixels(w, h)?;
    if (h, w) == (img.height, img.width) {
        return Ok(img.clone());
    }
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .ok_or_else(|| Error::Internal("Rgb8 data does not match its size".into()))?;
    let out = image::imageops::resize(
        &buf,
        w as u32,
        h as u32,
        image::imageops::FilterType::CatmullRom,
    );
    Rgb8::new(w, h, out.into_raw())
}

/// A camera image as the encoder's input on a `height x width` canvas:
/// resized when its size differs (Catmull-Rom,
/// [`resize_to`]), then
/// [`image_from_rgb8`]. What `ewam vae encode`, the bundle call and
/// `serve --bundle` all feed the VAE.
pub fn canvas_image(
    cfg: &WanVaeConfig,
    img: &Rgb8,
    height: usize,
    width: usize,
) -> Result<Feature> {
    image_from_rgb8(cfg, &resize_to(img, height, width)?)
}

/// The instruction that goes with [`camera_image`]'s scene (the demo's).
pub const CAMERA_INSTRUCTION: &str = "pick up the red block and put it in the blue bowl";

/// A synthetic camera image `height x width`: a table top seen from above
/// (wood-coloured gradient), a red block, a blue bowl and a gripper shadow.
pub fn camera_image(height: usize, width: usize) -> Result<Rgb8> {
    let (h, w) = (height as f32, width as f32);
    let mut data = Vec::with_capacity(height * width * 3);
    for y in 0..height {
        for x in 0..width {
            let (fx, fy) = (x as f32 / w, y as f32 / h);
            // table: warm gradient with faint grain
            let grain = ((x * 31 + y * 17) % 13) as f32 / 13.0 * 12.0;
            let mut rgb = [
                150.0 + 60.0 * fy + grain,
                110.0 + 40.0 * fy + grain,
                70.0 + 20.0 * fx,
            ];
            // blue bowl: a ring around (0.7, 0.6)
            let r = ((fx - 0.7).powi(2) + (fy - 0.6).powi(2) * (h * h) / (w * w)).sqrt();
            if r < 0.16 {
                rgb = if r > 0.12 {
                    [40.0, 70.0, 200.0]
                } else {
                    [80.0, 120.0, 230.0]
                };
            }
            // red block: a square at (0.3, 0.4)
            if (fx - 0.3).abs() < 0.07 && (fy - 0.4).abs() < 0.07 * w / h {
                rgb = [210.0 - 40.0 * fy, 30.0, 35.0];
            }
            // gripper shadow: a dark bar from the top
            if (fx - 0.45).abs() < 0.03 && fy < 0.25 {
                rgb = rgb.map(|c| c * 0.45);
            }
            data.extend(rgb.map(|c| c.clamp(0.0, 255.0) as u8));
        }
    }
    Rgb8::new(width, height, data)
}

/// A smooth synthetic frame `h x w`: colour gradients (Qwen3-VL's bench
/// and the server's warm-up).
pub fn gradient_image(h: usize, w: usize) -> Result<Rgb8> {
    let mut data = Vec::with_capacity(h * w * 3);
    for y in 0..h {
        for x in 0..w {
            data.push((x * 255 / w.max(1)) as u8);
            data.push((y * 255 / h.max(1)) as u8);
            data.push(((x + y) * 97 % 256) as u8);
        }
    }
    Rgb8::new(w, h, data)
}
