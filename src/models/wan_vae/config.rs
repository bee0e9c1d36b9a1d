//! Wan2.2 VAE configuration: a diffusers `AutoencoderKLWan` `config.json`.
//!
//! ```text
//! { _class_name: "AutoencoderKLWan", base_dim, decoder_base_dim, z_dim, dim_mult,
//!   num_res_blocks, attn_scales, temperal_downsample, dropout, is_residual,
//!   in_channels, out_channels, patch_size, scale_factor_temporal,
//!   scale_factor_spatial, latents_mean [z_dim], latents_std [z_dim] }
//! ```
//!
//! Reading follows diffusers (0.4x, `autoencoder_kl_wan.py`): a missing field
//! takes `AutoencoderKLWan.__init__`'s default ([`WanVaeConfig::diffusers_default`]),
//! a `null` `decoder_base_dim` means `base_dim`, and keys the constructor does
//! not take (`_diffusers_version`, `clip_output`, ...) are ignored. Errors
//! are [`Error::Config`] naming the field.
//!
//! Supported ([`WanVaeConfig::validate`]): the Wan2.2 layout, `is_residual`
//! (residual down/up blocks with the `AvgDown3D`/`DupUp3D` shortcuts), RGB
//! images patchified by `patch_size` (`in_channels = out_channels =
//! 3 * patch_size^2`), `scale_factor_spatial = patch_size * 2^(levels - 1)` and
//! `scale_factor_temporal = 2^(temporal downsamplings)`. `attn_scales` and
//! `dropout` do not affect the residual layout at inference (diffusers never
//! reads them there) and are kept only for [`WanVaeConfig::to_json`].
//!
//! Channel widths: the encoder's levels are `base_dim * [1, dim_mult...]`
//! ([`WanVaeConfig::encoder_dims`]), the decoder's
//! `decoder_base_dim * [dim_mult[-1], dim_mult reversed...]`
//! ([`WanVaeConfig::decoder_dims`]); the encoder ends in `2 z_dim` channels
//! (mean and log-variance), of which `mu` is the first `z_dim`.

use serde::de::DeserializeOwned;
use serde_json::{json, Map, Value};

use crate::models::ewam::bounds::MAX_DIM;
use crate::{Error, Result};

/// Preset names accepted by [`WanVaeConfig::preset`].
pub const PRESETS: &[&str] = &["tiny", "small", "paper"];

/// The diffusers class this config describes.
pub const CLASS_NAME: &str = "AutoencoderKLWan";

/// TI2V-5B's `latents_mean` (Wan2.2-TI2V-5B-Diffusers `vae/config.json`).
pub const PAPER_LATENTS_MEAN: [f64; 48] = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813,
    0.0891, 0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108,
    -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313,
    -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944,
    0.3573, -0.0548, -0.1681, -0.0667,
];

/// TI2V-5B's `latents_std`.
pub const PAPER_LATENTS_STD: [f64; 48] = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
];

/// An `AutoencoderKLWan` configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct WanVaeConfig {
    /// Encoder width of level 0.
    pub base_dim: usize,
    /// Decoder base width (diffusers: `None` = `base_dim`; resolved here).
    pub decoder_base_dim: usize,
    /// Latent channels.
    pub z_dim: usize,
    /// Width multipliers per level.
    pub dim_mult: Vec<usize>,
    /// Residual blocks per encoder level (the decoder has one more per level).
    pub num_res_blocks: usize,
    /// Unused by the residual layout; kept for `to_json`.
    pub attn_scales: Vec<f64>,
    /// Per downsampling level (`len(dim_mult) - 1`): whether it also halves time.
    pub temperal_downsample: Vec<bool>,
    /// Unused at inference; kept for `to_json`.
    pub dropout: f64,
    /// Residual down/up blocks (Wan2.2); the only layout supported.
    pub is_residual: bool,
    pub in_channels: usize,
    pub out_channels: usize,
    /// Spatial patch side p (diffusers `None` reads as 1).
    pub patch_size: usize,
    pub scale_factor_temporal: usize,
    pub scale_factor_spatial: usize,
    /// Per-channel latent statistics, length `z_dim`.
    pub latents_mean: Vec<f64>,
    pub latents_std: Vec<f64>,
}

/// Field reader of one JSON object: absent or `null` fields take defaults.
struct Obj<'a>(&'a Map<String, Value>);

impl Obj<'_> {
    fn get<T: DeserializeOwned>(&self, name: &str, default: T) -> Result<T> {
        match self.0.get(name) {
            None | Some(Value::Null) => Ok(default),
            Some(v) => serde_json::from_value(v.clone())
                .map_err(|e| Error::config(name, format!("{e} (got {v})"))),
        }
    }
}

fn positive(field: &str, v: usize) -> Result<()> {
    if v == 0 || v > MAX_DIM {
        return Err(Error::config(field, format!("{v} is not in 1..={MAX_DIM}")));
    }
    Ok(())
}

impl WanVaeConfig {
    /// `AutoencoderKLWan()`'s defaults (what a missing field reads as): the
    /// Wan2.1 VAE, which [`WanVaeConfig::validate`] rejects (`is_residual`).
    pub fn diffusers_default() -> WanVaeConfig {
        WanVaeConfig {
            base_dim: 96,
            decoder_base_dim: 96,
            z_dim: 16,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            attn_scales: vec![],
            temperal_downsample: vec![false, true, true],
            dropout: 0.0,
            is_residual: false,
            in_channels: 3,
            out_channels: 3,
            patch_size: 1,
            scale_factor_temporal: 4,
            scale_factor_spatial: 8,
            latents_mean: vec![
                -0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508, 0.4134,
                -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921,
            ],
            latents_std: vec![
                2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743, 3.2687, 2.1526,
                2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160,
            ],
        }
    }

    /// Parse a `config.json` (no validation; see [`WanVaeConfig::validate`]).
    pub fn from_json(text: &str) -> Result<WanVaeConfig> {
        let root: Value = serde_json::from_str(text)
            .map_err(|e| Error::config("(root)", format!("not valid JSON: {e}")))?;
        let Value::Object(map) = &root else {
            return Err(Error::config(
                "(root)",
                format!("expected a JSON object, got {root}"),
            ));
        };
        let o = Obj(map);
        let class: String = o.get("_class_name", CLASS_NAME.to_string())?;
        if class != CLASS_NAME {
            return Err(Error::config(
                "_class_name",
                format!("{class:?}: not a Wan VAE (expected {CLASS_NAME:?})"),
            ));
        }
        let d = Self::diffusers_default();
        let base_dim: usize = o.get("base_dim", d.base_dim)?;
        Ok(WanVaeConfig {
            base_dim,
            decoder_base_dim: o.get("decoder_base_dim", base_dim)?,
            z_dim: o.get("z_dim", d.z_dim)?,
            dim_mult: o.get("dim_mult", d.dim_mult)?,
            num_res_blocks: o.get("num_res_blocks", d.num_res_blocks)?,
            attn_scales: o.get("attn_scales", d.attn_scales)?,
            temperal_downsample: o.get("temperal_downsample", d.temperal_downsample)?,
            dropout: o.get("dropout", d.dropout)?,
            is_residual: o.get("is_residual", d.is_residual)?,
            in_channels: o.get("in_channels", d.in_channels)?,
            out_channels: o.get("out_channels", d.out_channels)?,
            patch_size: o.get("patch_size", d.patch_size)?,
            scale_factor_temporal: o.get("scale_factor_temporal", d.scale_factor_temporal)?,
            scale_factor_spatial: o.get("scale_factor_spatial", d.scale_factor_spatial)?,
            latents_mean: o.get("latents_mean", d.latents_mean)?,
            latents_std: o.get("latents_std", d.latents_std)?,
        })
    }

    /// Parse and validate.
    pub fn from_json_validated(text: &str) -> Result<WanVaeConfig> {
        let c = Self::from_json(text)?;
        c.validate()?;
        Ok(c)
    }

    /// Read, parse and validate `path` (a VAE directory's `config.json`);
    /// errors name the file.
    pub fn load(path: &std::path::Path) -> Result<WanVaeConfig> {
        let text = crate::files::read_to_string(path)?;
        Self::from_json_validated(&text).map_err(|e| match e {
            Error::Config { field, message } => Error::Config {
                field,
                message: format!("{message} (in {})", path.display()),
            },
            other => other,
        })
    }

    /// Check everything the engine relies on (module docs).
    pub fn validate(&self) -> Result<()> {
        positive("base_dim", self.base_dim)?;
        positive("decoder_base_dim", self.decoder_base_dim)?;
        positive("z_dim", self.z_dim)?;
        positive("num_res_blocks", self.num_res_blocks)?;
        positive("patch_size", self.patch_size)?;
        if !self.is_residual {
            return Err(Error::config(
                "is_residual",
                "false (the Wan2.1 layout) is not supported: only the Wan2.2 residual layout",
            ));
        }
        let levels = self.dim_mult.len();
        if levels < 2 {
            return Err(Error::config(
                "dim_mult",
                format!("{:?}: needs at least 2 levels", self.dim_mult),
            ));
        }
        for (i, &m) in self.dim_mult.iter().enumerate() {
            positive(&format!("dim_mult[{i}]"), m)?;
            positive("base_dim * dim_mult", self.base_dim * m)?;
            positive("decoder_base_dim * dim_mult", self.decoder_base_dim * m)?;
        }
        if self.temperal_downsample.len() != levels - 1 {
            return Err(Error::config(
                "temperal_downsample",
                format!(
                    "{} entries, expected len(dim_mult) - 1 = {}",
                    self.temperal_downsample.len(),
                    levels - 1
                ),
            ));
        }
        let rgb = 3 * self.patch_size * self.patch_size;
        for (field, v) in [
            ("in_channels", self.in_channels),
            ("out_channels", self.out_channels),
        ] {
            if v != rgb {
                return Err(Error::config(
                    field,
                    format!("{v}, expected 3 * patch_size^2 = {rgb} (RGB images)"),
                ));
            }
        }
        if self.scale_factor_spatial != self.spatial_factor() {
            return Err(Error::config(
                "scale_factor_spatial",
                format!(
                    "{}, but patch_size {} and {} downsamplings give {}",
                    self.scale_factor_spatial,
                    self.patch_size,
                    levels - 1,
                    self.spatial_factor()
                ),
            ));
        }
        let temporal = 1usize << self.temperal_downsample.iter().filter(|&&t| t).count();
        if self.scale_factor_temporal != temporal {
            return Err(Error::config(
                "scale_factor_temporal",
                format!(
                    "{}, but temperal_downsample {:?} gives {temporal}",
                    self.scale_factor_temporal, self.temperal_downsample
                ),
            ));
        }
        self.validate_shortcuts()?;
        self.validate_stats()
    }

    /// `AvgDown3D` / `DupUp3D` need their channel ratios to divide.
    fn validate_shortcuts(&self) -> Result<()> {
        let e = self.encoder_dims();
        for i in 0..self.dim_mult.len() {
            let factor = self.down_factor_t(i) * self.down_factor_s(i).pow(2);
            if (e[i] * factor) % e[i + 1] != 0 {
                return Err(Error::config(
                    format!("dim_mult[{i}]"),
                    format!(
                        "encoder level {i}: {} channels x {factor} (AvgDown3D) is not a multiple of {}",
                        e[i], e[i + 1]
                    ),
                ));
            }
        }
        let d = self.decoder_dims();
        for i in 0..self.dim_mult.len() - 1 {
            let factor = self.up_factor_t(i) * 4;
            if (d[i + 1] * factor) % d[i] != 0 {
                return Err(Error::config(
                    "dim_mult",
                    format!(
                        "decoder level {i}: {} channels x {factor} (DupUp3D) is not a multiple of {}",
                        d[i + 1],
                        d[i]
                    ),
                ));
            }
        }
        Ok(())
    }

    fn validate_stats(&self) -> Result<()> {
        for (field, v) in [
            ("latents_mean", &self.latents_mean),
            ("latents_std", &self.latents_std),
        ] {
            if v.len() != self.z_dim {
                return Err(Error::config(
                    field,
                    format!("{} values, expected z_dim = {}", v.len(), self.z_dim),
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::config(
                    format!("{field}[{i}]"),
                    format!("{} is not finite", v[i]),
                ));
            }
        }
        if let Some(i) = self.latents_std.iter().position(|&s| s <= 0.0) {
            return Err(Error::config(
                format!("latents_std[{i}]"),
                format!("{} is not positive", self.latents_std[i]),
            ));
        }
        Ok(())
    }

    /// Encoder widths: `base_dim * [1, dim_mult...]` (level i maps
    /// `dims[i] -> dims[i + 1]`).
    pub fn encoder_dims(&self) -> Vec<usize> {
        std::iter::once(1)
            .chain(self.dim_mult.iter().copied())
            .map(|m| self.base_dim * m)
            .collect()
    }

    /// Decoder widths: `decoder_base_dim * [dim_mult[-1], dim_mult reversed...]`
    /// (`dims[0]` is the mid block's, up block i maps `dims[i] -> dims[i + 1]`).
    pub fn decoder_dims(&self) -> Vec<usize> {
        let last = self.dim_mult.last().copied().unwrap_or(1);
        std::iter::once(last)
            .chain(self.dim_mult.iter().rev().copied())
            .map(|m| self.decoder_base_dim * m)
            .collect()
    }

    /// Whether encoder level `i` downsamples in space (all but the last).
    pub fn downsamples(&self, i: usize) -> bool {
        i + 1 < self.dim_mult.len()
    }

    /// Spatial factor of encoder level `i`'s `AvgDown3D` shortcut (2 or 1).
    pub fn down_factor_s(&self, i: usize) -> usize {
        if self.downsamples(i) {
            2
        } else {
            1
        }
    }

    /// Temporal factor of encoder level `i` (2 where it also halves time).
    pub fn down_factor_t(&self, i: usize) -> usize {
        if self.downsamples(i) && self.temperal_downsample.get(i) == Some(&true) {
            2
        } else {
            1
        }
    }

    /// Temporal factor of decoder up block `i` (`temperal_downsample`
    /// reversed; the last block does not upsample).
    pub fn up_factor_t(&self, i: usize) -> usize {
        let n = self.temperal_downsample.len();
        if i < n && self.temperal_downsample[n - 1 - i] {
            2
        } else {
            1
        }
    }

    /// `patch_size * 2^(levels - 1)`: image pixels per latent pixel per side.
    pub fn spatial_factor(&self) -> usize {
        self.patch_size << (self.dim_mult.len().saturating_sub(1))
    }

    /// The latent grid `(H / f, W / f)` of an `H x W` image; sides that are
    /// not multiples of the spatial factor are an error naming them.
    pub fn latent_hw(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        let f = self.spatial_factor();
        for (name, v) in [("height", height), ("width", width)] {
            if v == 0 || v % f != 0 {
                return Err(Error::arg(
                    "wan vae",
                    name,
                    format!("{v} is not a positive multiple of the spatial factor {f}"),
                ));
            }
        }
        Ok((height / f, width / f))
    }

    /// A `config.json` that diffusers' `AutoencoderKLWan.from_pretrained`
    /// loads into this configuration.
    pub fn to_json(&self) -> String {
        let v = json!({
            "_class_name": CLASS_NAME,
            "_diffusers_version": "0.43.0",
            "attn_scales": self.attn_scales,
            "base_dim": self.base_dim,
            "decoder_base_dim": self.decoder_base_dim,
            "dim_mult": self.dim_mult,
            "dropout": self.dropout,
            "in_channels": self.in_channels,
            "is_residual": self.is_residual,
            "latents_mean": self.latents_mean,
            "latents_std": self.latents_std,
            "num_res_blocks": self.num_res_blocks,
            "out_channels": self.out_channels,
            "patch_size": self.patch_size,
            "scale_factor_spatial": self.scale_factor_spatial,
            "scale_factor_temporal": self.scale_factor_temporal,
            "temperal_downsample": self.temperal_downsample,
            "z_dim": self.z_dim,
        });
        serde_json::to_string_pretty(&v).expect("a JSON value always serialises")
    }

    /// A preset by name (see [`PRESETS`]).
    pub fn preset(name: &str) -> Result<WanVaeConfig> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "paper" => Ok(Self::paper()),
            _ => Err(Error::arg(
                "wan vae preset",
                "name",
                format!("{name:?} is not one of {PRESETS:?}"),
            )),
        }
    }

    /// The Wan2.2 layout at given widths, with latent statistics of length
    /// `z_dim` (a gentle deterministic spread: mean in [-0.25, 0.25], std in
    /// [0.5, 1.5], multiples of 1/64).
    fn layout(base_dim: usize, decoder_base_dim: usize, z_dim: usize) -> WanVaeConfig {
        // multiples of 1/64: exact in binary and through JSON
        let spread = |i: usize| ((i * 7919) % 65) as f64 / 64.0;
        WanVaeConfig {
            base_dim,
            decoder_base_dim,
            z_dim,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            attn_scales: vec![],
            temperal_downsample: vec![false, true, true],
            dropout: 0.0,
            is_residual: true,
            in_channels: 12,
            out_channels: 12,
            patch_size: 2,
            scale_factor_temporal: 4,
            scale_factor_spatial: 16,
            latents_mean: (0..z_dim).map(|i| 0.5 * spread(i) - 0.25).collect(),
            latents_std: (0..z_dim).map(|i| 0.5 + spread(i + 13)).collect(),
        }
    }

    /// Wan2.2 TI2V-5B (`Wan-AI/Wan2.2-TI2V-5B-Diffusers`, `vae/`).
    pub fn paper() -> WanVaeConfig {
        WanVaeConfig {
            latents_mean: PAPER_LATENTS_MEAN.to_vec(),
            latents_std: PAPER_LATENTS_STD.to_vec(),
            ..Self::layout(160, 256, 48)
        }
    }

    /// Demo size matching the `tiny` policy preset (`video.latent_channels`
    /// 4): widths 8 / 8.
    pub fn tiny() -> WanVaeConfig {
        Self::layout(8, 8, 4)
    }

    /// Demo size matching the `small` policy preset (`video.latent_channels`
    /// 48): widths 16 / 24.
    pub fn small() -> WanVaeConfig {
        Self::layout(16, 24, 48)
    }
}
