//! Qwen3-VL image preprocessing (SPEC section 11), as transformers'
//! `Qwen2VLImageProcessor` does it: RGB pixels in, flattened patches in
//! merge-block order out.
//!
//! For an image of `H x W` pixels, patch size `P`, temporal patch `T` and
//! merge size `M`:
//!
//! 1. size: `(H', W') = smart_resize(H, W, P * M, min_pixels, max_pixels)`;
//!    an image whose sides are multiples of `P * M` and whose pixel count is
//!    within the limits keeps its size (and then the output matches
//!    transformers bit for bit); any other is resized to `(H', W')` with the
//!    `image` crate's Catmull-Rom filter (cubic, a = -0.5, support widened
//!    when downscaling, output rounded to u8), the engine's choice
//!    (transformers uses PIL's or torchvision's bicubic): close, but parity is
//!    promised only for unresized images;
//! 2. values: `v = (f32(x * rescale_factor) - mean_c) / std_c`, the
//!    rescale in f64 rounded to f32, the normalisation in f32 (transformers'
//!    NumPy path exactly; its torchvision path fuses the two and differs by
//!    at most one f32 ulp);
//! 3. patches: the grid is `(1, gh, gw) = (1, H'/P, W'/P)`; patch rows come
//!    in merge-block order (block row, block column, row in block, column in
//!    block), each row `(c, t, py, px)` with the one frame repeated `T`
//!    times: `pixel_values[Np = gh * gw, 3 * T * P * P]`.

use std::path::Path;

use serde_json::Value;

use crate::images::{resize_to, Rgb8, MAX_IMAGE_PIXELS};
use crate::{Error, Result};

/// Largest width / height ratio `smart_resize` accepts (as transformers).
pub const MAX_ASPECT_RATIO: f64 = 200.0;

/// The fields of a checkpoint's `preprocessor_config.json` the preprocessing
/// uses (`Qwen2VLImageProcessor`'s; a missing or `null` field takes that
/// class's default). The pixel limits are `min_pixels`/`max_pixels` when
/// present, else `size.shortest_edge`/`size.longest_edge` (transformers 5's
/// form, as in Qwen3-VL-2B's file), else `size.min_pixels`/`size.max_pixels`.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageProcessorConfig {
    /// Per channel (RGB); default CLIP's.
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    /// Default 1/255.
    pub rescale_factor: f64,
    pub do_resize: bool,
    pub do_rescale: bool,
    pub do_normalize: bool,
    /// Spatial patch side P (default 14).
    pub patch_size: usize,
    /// Frames per patch T (default 2).
    pub temporal_patch_size: usize,
    /// Spatial merge M (default 2).
    pub merge_size: usize,
    /// `min_pixels` or `size.shortest_edge` (default 56 * 56).
    pub min_pixels: usize,
    /// `max_pixels` or `size.longest_edge` (default 28 * 28 * 1280).
    pub max_pixels: usize,
}

/// OpenAI CLIP's mean and std, `Qwen2VLImageProcessor`'s defaults.
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

impl ImageProcessorConfig {
    /// Parse and validate `path` (`preprocessor_config.json`).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = crate::files::read_to_string(path)?;
        Self::from_json_str(&text, path)
    }

    /// Parse and validate JSON text; `name` is what errors call it.
    pub fn from_json_str(text: &str, name: impl AsRef<Path>) -> Result<Self> {
        let name = name.as_ref().to_path_buf();
        let v: Value = serde_json::from_str(text).map_err(|e| Error::File {
            path: name.clone(),
            message: format!("not valid JSON: {e}"),
        })?;
        Self::from_json(&v, &name)
    }

    /// From a parsed `preprocessor_config.json`.
    pub fn from_json(v: &Value, name: &Path) -> Result<Self> {
        let f = Fields { v, name };
        let size = v.get("size");
        let pixels = |top: &str, edge: &str, default: usize| -> Result<usize> {
            if f.get(top).is_some() {
                return f.usize(top, default);
            }
            for key in [edge, top] {
                if let Some(x) = size.and_then(|s| s.get(key)).filter(|x| !x.is_null()) {
                    return f.usize_value(&format!("size.{key}"), x);
                }
            }
            Ok(default)
        };
        let cfg = ImageProcessorConfig {
            image_mean: f.rgb("image_mean", CLIP_MEAN)?,
            image_std: f.rgb("image_std", CLIP_STD)?,
            rescale_factor: f.f64("rescale_factor", 1.0 / 255.0)?,
            do_resize: f.bool("do_resize", true)?,
            do_rescale: f.bool("do_rescale", true)?,
            do_normalize: f.bool("do_normalize", true)?,
            patch_size: f.usize("patch_size", 14)?,
            temporal_patch_size: f.usize("temporal_patch_size", 2)?,
            merge_size: f.usize("merge_size", 2)?,
            min_pixels: pixels("min_pixels", "shortest_edge", 56 * 56)?,
            max_pixels: pixels("max_pixels", "longest_edge", 28 * 28 * 1280)?,
        };
        cfg.validate().map_err(|e| Error::File {
            path: name.to_path_buf(),
            message: e.to_string(),
        })?;
        Ok(cfg)
    }

    /// Every field in range: positive sizes within [`MAX_PATCH`],
    /// [`MAX_TEMPORAL_PATCH`], [`MAX_MERGE`] and
    /// [`crate::images::MAX_IMAGE_PIXELS`], `min_pixels <= max_pixels`,
    /// finite means, finite non-zero stds, a finite positive rescale factor.
    pub fn validate(&self) -> Result<()> {
        for (field, v, max) in [
            ("patch_size", self.patch_size, MAX_PATCH),
            (
                "temporal_patch_size",
                self.temporal_patch_size,
                MAX_TEMPORAL_PATCH,
            ),
            ("merge_size", self.merge_size, MAX_MERGE),
            ("max_pixels", self.max_pixels, MAX_IMAGE_PIXELS),
        ] {
            if v == 0 {
                return Err(Error::config(field, "must be positive"));
            }
            if v > max {
                return Err(Error::config(field, format!("{v} is over the bound {max}")));
            }
        }
        if self.min_pixels > self.max_pixels {
            return Err(Error::config(
                "min_pixels",
                format!("{} is over max_pixels {}", self.min_pixels, self.max_pixels),
            ));
        }
        if self.image_mean.iter().any(|m| !m.is_finite()) {
            return Err(Error::config("image_mean", "must be finite"));
        }
        if self.image_std.iter().any(|s| !s.is_finite() || *s == 0.0) {
            return Err(Error::config("image_std", "must be finite and non-zero"));
        }
        if !(self.rescale_factor.is_finite() && self.rescale_factor > 0.0) {
            return Err(Error::config(
                "rescale_factor",
                "must be finite and positive",
            ));
        }
        Ok(())
    }

    /// The size an `height x width` image is preprocessed at: [`smart_resize`]'s
    /// (with `do_resize`), else its own, whose sides must then be multiples of
    /// `P * M`.
    pub fn resized_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        let factor = self.factor();
        if self.do_resize {
            return smart_resize(height, width, factor, self.min_pixels, self.max_pixels);
        }
        if height % factor != 0 || width % factor != 0 {
            return Err(Error::arg(
                "image preprocessing",
                "do_resize",
                format!(
                    "is false, but the image ({height} x {width}) has a side that is not a multiple of patch_size * merge_size = {factor}"
                ),
            ));
        }
        Ok((height, width))
    }

    /// The VL tokens of an `height x width` image (one frame): its merged
    /// patches at [`Self::resized_size`], computed from the size alone.
    pub fn image_tokens(&self, height: usize, width: usize) -> Result<usize> {
        let (h, w) = self.resized_size(height, width)?;
        let p = self.patch_size;
        Ok((h / p) * (w / p) / (self.merge_size * self.merge_size))
    }

    /// `P * M`: the side every (resized) image is a multiple of.
    pub fn factor(&self) -> usize {
        self.patch_size * self.merge_size
    }

    /// Values per patch row: `3 * T * P * P`.
    pub fn patch_dim(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

/// Largest `patch_size` accepted (Qwen3-VL's is 16).
pub const MAX_PATCH: usize = 64;
/// Largest `temporal_patch_size` accepted (Qwen3-VL's is 2).
pub const MAX_TEMPORAL_PATCH: usize = 16;
/// Largest `merge_size` accepted (Qwen3-VL's is 2).
pub const MAX_MERGE: usize = 16;

/// Typed reads of `preprocessor_config.json` fields, errors naming them.
struct Fields<'a> {
    v: &'a Value,
    name: &'a Path,
}

impl Fields<'_> {
    /// The field's value; `null` counts as absent (Python's `None`).
    fn get(&self, field: &str) -> Option<&Value> {
        self.v.get(field).filter(|x| !x.is_null())
    }

    fn err(&self, field: &str, want: &str, got: &Value) -> Error {
        Error::config(
            field,
            format!("in {}: expected {want}, got {got}", self.name.display()),
        )
    }

    fn usize(&self, field: &str, default: usize) -> Result<usize> {
        match self.get(field) {
            None => Ok(default),
            Some(x) => self.usize_value(field, x),
        }
    }

    fn usize_value(&self, field: &str, x: &Value) -> Result<usize> {
        x.as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| self.err(field, "a non-negative integer", x))
    }

    fn f64(&self, field: &str, default: f64) -> Result<f64> {
        match self.get(field) {
            None => Ok(default),
            Some(x) => x.as_f64().ok_or_else(|| self.err(field, "a number", x)),
        }
    }

    fn bool(&self, field: &str, default: bool) -> Result<bool> {
        match self.get(field) {
            None => Ok(default),
            Some(x) => x
                .as_bool()
                .ok_or_else(|| self.err(field, "true or false", x)),
        }
    }

    /// Three numbers, or one for all channels.
    fn rgb(&self, field: &str, default: [f32; 3]) -> Result<[f32; 3]> {
        let Some(x) = self.get(field) else {
            return Ok(default);
        };
        if let Some(s) = x.as_f64() {
            return Ok([s as f32; 3]);
        }
        let list: Option<Vec<f32>> = x
            .as_array()
            .and_then(|a| a.iter().map(|e| e.as_f64().map(|f| f as f32)).collect());
        match list.as_deref() {
            Some(&[r, g, b]) => Ok([r, g, b]),
            _ => Err(self.err(field, "three numbers (R, G, B)", x)),
        }
    }
}

/// One image's patches.
#[derive(Clone, Debug, PartialEq)]
pub struct Patches {
    /// `[gh * gw, 3 * T * P * P]`, rows in merge-block order.
    pub pixel_values: Vec<f32>,
    /// `(1, gh, gw)`: transformers' `image_grid_thw` row.
    pub grid_thw: [usize; 3],
}

/// Merged image tokens (`<|image_pad|>` count) of a grid: `t * h * w / M^2`
/// (0 for a zero `merge`, which a validated config never has).
pub fn merged_tokens(grid_thw: [usize; 3], merge: usize) -> usize {
    match merge {
        0 => 0,
        m => grid_thw[0] * (grid_thw[1] / m) * (grid_thw[2] / m),
    }
}

/// transformers' `smart_resize`: the `(height, width)` nearest the image's
/// aspect ratio with both sides multiples of `factor` and the pixel count in
/// `[min_pixels, max_pixels]`. Python's rounding is kept: `round` halves to
/// even, then `floor`/`ceil` after scaling by `beta`.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize)> {
    if height == 0 || width == 0 || factor == 0 {
        return Err(Error::arg(
            "smart_resize",
            "size",
            format!("{height} x {width} with factor {factor} is empty"),
        ));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    let ratio = h.max(w) / h.min(w);
    if ratio > MAX_ASPECT_RATIO {
        return Err(Error::arg(
            "image",
            "size",
            format!("{width} x {height} (width x height): aspect ratio {ratio} is over {MAX_ASPECT_RATIO}"),
        ));
    }
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as usize, w_bar as usize))
}

/// The image at the size the preprocessing uses: itself when
/// [`smart_resize`] keeps its size, else resized (Catmull-Rom; see the
/// module doc). With `do_resize` off the sides must already be multiples of
/// `P * M`.
pub fn resized(img: &Rgb8, cfg: &ImageProcessorConfig) -> Result<Rgb8> {
    cfg.validate()?;
    let (h, w) = cfg.resized_size(img.height, img.width)?;
    if (h, w) == (img.height, img.width) {
        return Ok(img.clone());
    }
    resize_to(img, h, w)
}

/// Per-channel planes `[3][H * W]` of `v = (f32(x * rescale) - mean_c) / std_c`
/// (each step only when its `do_*` flag is on).
fn planes(img: &Rgb8, cfg: &ImageProcessorConfig) -> [Vec<f32>; 3] {
    let n = img.width * img.height;
    let mut out: [Vec<f32>; 3] = std::array::from_fn(|_| Vec::with_capacity(n));
    for px in img.data.chunks_exact(3) {
        for (c, plane) in out.iter_mut().enumerate() {
            let x = px[c] as f64;
            let mut v = if cfg.do_rescale {
                (x * cfg.rescale_factor) as f32
            } else {
                x as f32
            };
            if cfg.do_normalize {
                v = (v - cfg.image_mean[c]) / cfg.image_std[c];
            }
            plane.push(v);
        }
    }
    out
}

/// Preprocess one image (see the module doc for the math and the order).
pub fn preprocess(img: &Rgb8, cfg: &ImageProcessorConfig) -> Result<Patches> {
    let img = resized(img, cfg)?;
    let (p, t, m) = (cfg.patch_size, cfg.temporal_patch_size, cfg.merge_size);
    let (gh, gw) = (img.height / p, img.width / p);
    let planes = planes(&img, cfg);
    let mut pv = Vec::with_capacity(gh * gw * cfg.patch_dim());
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for mh in 0..m {
                for mw in 0..m {
                    let (y0, x0) = ((bh * m + mh) * p, (bw * m + mw) * p);
                    for plane in &planes {
                        for _ in 0..t {
                            for py in 0..p {
                                let row = (y0 + py) * img.width + x0;
                                pv.extend_from_slice(&plane[row..row + p]);
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(Patches {
        pixel_values: pv,
        grid_thw: [1, gh, gw],
    })
}

/// Preprocess several images and concatenate them as transformers does:
/// `pixel_values` rows image after image, one `grid_thw` per image.
pub fn preprocess_all(
    images: &[Rgb8],
    cfg: &ImageProcessorConfig,
) -> Result<(Vec<f32>, Vec<[usize; 3]>)> {
    let mut pv = Vec::new();
    let mut grids = Vec::with_capacity(images.len());
    for (i, img) in images.iter().enumerate() {
        let p = preprocess(img, cfg)
            .map_err(|e| Error::arg("image preprocessing", format!("image {i}"), e.to_string()))?;
        pv.extend(p.pixel_values);
        grids.push(p.grid_thw);
    }
    Ok((pv, grids))
}
