//! Wan2.2 VAE weights: the typed tensors of an `AutoencoderKLWan`, generic
//! over their storage, and the loader of a diffusers directory
//! (`config.json` + `diffusion_pytorch_model.safetensors`).
//!
//! [`build`] (and its halves [`build_encoder`], [`build_decoder`]) is the one
//! place that knows every tensor: it asks `get(name, shape)` for each by its
//! diffusers name and stored shape, so the GPU side builds `WanVaeWeights<Val>`,
//! the CPU references `WanVaeWeights<HostTensor>` ([`load_host`]) and
//! [`schema`] the `(name, shape)` list with `T = ()`. Names (`C` a level's
//! width; every conv has a bias):
//!
//! ```text
//! encoder.conv_in.weight                                  [e0, 12, 3, 3, 3]
//! encoder.down_blocks.{i}.resnets.{j}.norm1|norm2.gamma  [C, 1, 1, 1]
//! encoder.down_blocks.{i}.resnets.{j}.conv1|conv2.weight [Cout, Cin, 3, 3, 3]
//! encoder.down_blocks.{i}.resnets.{j}.conv_shortcut.weight [Cout, Cin, 1, 1, 1] (Cin != Cout)
//! encoder.down_blocks.{i}.downsampler.resample.1.weight  [C, C, 3, 3]     (i < levels-1)
//! encoder.down_blocks.{i}.downsampler.time_conv.weight   [C, C, 3, 1, 1]  (temporal levels)
//! encoder.mid_block.resnets.{0,1}.*                      (residual blocks C -> C)
//! encoder.mid_block.attentions.0.norm.gamma              [C, 1, 1]
//! encoder.mid_block.attentions.0.to_qkv.weight           [3C, C, 1, 1]
//! encoder.mid_block.attentions.0.proj.weight             [C, C, 1, 1]
//! encoder.norm_out.gamma [C, 1, 1, 1], encoder.conv_out.weight [2z, C, 3, 3, 3]
//! quant_conv.weight [2z, 2z, 1, 1, 1], post_quant_conv.weight [z, z, 1, 1, 1]
//! decoder.conv_in.weight                                  [d0, z, 3, 3, 3]
//! decoder.mid_block.*                                     (as the encoder's, at d0)
//! decoder.up_blocks.{i}.resnets.{j}.*                     (num_res_blocks + 1 blocks)
//! decoder.up_blocks.{i}.upsampler.resample.1.weight      [C, C, 3, 3]     (i < levels-1)
//! decoder.up_blocks.{i}.upsampler.time_conv.weight       [2C, C, 3, 1, 1] (temporal levels)
//! decoder.norm_out.gamma [C, 1, 1, 1], decoder.conv_out.weight [12, C, 3, 3, 3]
//! ```
//!
//! Weights are kept in their stored shapes (a causal conv `[out, in, kt, kh,
//! kw]`, a 2D conv `[out, in, kh, kw]`, a norm gamma `[C, 1, 1(, 1)]`); the
//! consumers view them as they need (the single-frame encoder reads only the
//! last temporal tap `weight[:, :, kt - 1]`). The parameter-free shortcuts
//! (`AvgDown3D`, `DupUp3D`) have no tensors.
//!
//! Loading is strict: every schema tensor present with its shape and a float
//! dtype (F32/F16/BF16), nothing else in the file; the problems come as one
//! error naming each tensor. Only the single-file layout is read (a sharded
//! `diffusion_pytorch_model.safetensors.index.json` is an error saying so).

use std::path::{Path, PathBuf};

use super::config::WanVaeConfig;
use crate::files::checkpoint as files;
use crate::files::stfile::Header;
use crate::Result;

pub use crate::files::checkpoint::HostTensor;

/// The weights file of a diffusers directory.
pub const WEIGHTS_FILE: &str = "diffusion_pytorch_model.safetensors";
/// The shard index of a sharded one (not supported).
pub const INDEX_FILE: &str = "diffusion_pytorch_model.safetensors.index.json";

/// A convolution (causal 3D `[out, in, kt, kh, kw]` or 2D `[out, in, kh, kw]`)
/// with its bias `[out]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv<T> {
    pub weight: T,
    pub bias: T,
}

/// `WanResidualBlock`: `h = shortcut(x)`;
/// `x = conv1(silu(norm1(x)))`; `x = conv2(silu(norm2(x)))`; `x + h`,
/// norms `F.normalize(x, dim=C) * sqrt(C) * gamma`.
#[derive(Debug, Clone, PartialEq)]
pub struct ResBlock<T> {
    /// `[Cin, 1, 1, 1]`.
    pub norm1: T,
    /// 3x3x3, `Cin -> Cout`.
    pub conv1: Conv<T>,
    /// `[Cout, 1, 1, 1]`.
    pub norm2: T,
    /// 3x3x3, `Cout -> Cout`.
    pub conv2: Conv<T>,
    /// 1x1x1 `Cin -> Cout` where the widths differ, else identity.
    pub shortcut: Option<Conv<T>>,
}

/// `WanAttentionBlock`: single-head spatial self-attention per frame,
/// `x + proj(attn(qkv(norm(x))))`.
#[derive(Debug, Clone, PartialEq)]
pub struct Attention<T> {
    /// `[C, 1, 1]`.
    pub norm: T,
    /// 1x1 `C -> 3C` (q, k, v in that channel order).
    pub to_qkv: Conv<T>,
    /// 1x1 `C -> C`.
    pub proj: Conv<T>,
}

/// `WanMidBlock`: res, attention, res.
#[derive(Debug, Clone, PartialEq)]
pub struct MidBlock<T> {
    pub res0: ResBlock<T>,
    pub attn: Attention<T>,
    pub res1: ResBlock<T>,
}

/// `WanResample` (down or up): the 2D 3x3 conv `resample.1` and, on temporal
/// levels, the causal `(3, 1, 1)` `time_conv`.
#[derive(Debug, Clone, PartialEq)]
pub struct Resample<T> {
    /// `[C, C, 3, 3]` (downsampling: stride 2 after `ZeroPad2d(0, 1, 0, 1)`;
    /// upsampling: pad 1 after a nearest 2x upsample).
    pub conv: Conv<T>,
    /// Down `[C, C, 3, 1, 1]` stride 2 in time; up `[2C, C, 3, 1, 1]`.
    pub time_conv: Option<Conv<T>>,
}

/// `WanResidualDownBlock`: `num_res_blocks` residual blocks, then the
/// downsampler (all but the last level), plus the `AvgDown3D` shortcut.
#[derive(Debug, Clone, PartialEq)]
pub struct DownBlock<T> {
    pub resnets: Vec<ResBlock<T>>,
    pub downsampler: Option<Resample<T>>,
}

/// `WanResidualUpBlock`: `num_res_blocks + 1` residual blocks, then the
/// upsampler (all but the last level), plus the `DupUp3D` shortcut there.
#[derive(Debug, Clone, PartialEq)]
pub struct UpBlock<T> {
    pub resnets: Vec<ResBlock<T>>,
    pub upsampler: Option<Resample<T>>,
}

/// `WanEncoder3d` and `quant_conv`.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderWeights<T> {
    pub conv_in: Conv<T>,
    pub down_blocks: Vec<DownBlock<T>>,
    pub mid: MidBlock<T>,
    pub norm_out: T,
    /// 3x3x3 `C -> 2 z_dim`.
    pub conv_out: Conv<T>,
    /// 1x1x1 `2 z_dim -> 2 z_dim`.
    pub quant_conv: Conv<T>,
}

/// `post_quant_conv` and `WanDecoder3d`.
#[derive(Debug, Clone, PartialEq)]
pub struct DecoderWeights<T> {
    /// 1x1x1 `z_dim -> z_dim`.
    pub post_quant_conv: Conv<T>,
    pub conv_in: Conv<T>,
    pub mid: MidBlock<T>,
    pub up_blocks: Vec<UpBlock<T>>,
    pub norm_out: T,
    /// 3x3x3 `C -> out_channels`.
    pub conv_out: Conv<T>,
}

/// Every tensor of an `AutoencoderKLWan`.
#[derive(Debug, Clone, PartialEq)]
pub struct WanVaeWeights<T> {
    pub encoder: EncoderWeights<T>,
    pub decoder: DecoderWeights<T>,
}

type Get<'a, T> = dyn FnMut(&str, &[usize]) -> Result<T> + 'a;

fn conv<T>(get: &mut Get<T>, name: &str, out: usize, kernel: &[usize]) -> Result<Conv<T>> {
    let shape: Vec<usize> = [out].iter().chain(kernel).copied().collect();
    Ok(Conv {
        weight: get(&format!("{name}.weight"), &shape)?,
        bias: get(&format!("{name}.bias"), &[out])?,
    })
}

fn res_block<T>(get: &mut Get<T>, p: &str, cin: usize, cout: usize) -> Result<ResBlock<T>> {
    Ok(ResBlock {
        norm1: get(&format!("{p}.norm1.gamma"), &[cin, 1, 1, 1])?,
        conv1: conv(get, &format!("{p}.conv1"), cout, &[cin, 3, 3, 3])?,
        norm2: get(&format!("{p}.norm2.gamma"), &[cout, 1, 1, 1])?,
        conv2: conv(get, &format!("{p}.conv2"), cout, &[cout, 3, 3, 3])?,
        shortcut: if cin != cout {
            Some(conv(
                get,
                &format!("{p}.conv_shortcut"),
                cout,
                &[cin, 1, 1, 1],
            )?)
        } else {
            None
        },
    })
}

fn mid_block<T>(get: &mut Get<T>, p: &str, c: usize) -> Result<MidBlock<T>> {
    let a = format!("{p}.attentions.0");
    Ok(MidBlock {
        res0: res_block(get, &format!("{p}.resnets.0"), c, c)?,
        attn: Attention {
            norm: get(&format!("{a}.norm.gamma"), &[c, 1, 1])?,
            to_qkv: conv(get, &format!("{a}.to_qkv"), 3 * c, &[c, 1, 1])?,
            proj: conv(get, &format!("{a}.proj"), c, &[c, 1, 1])?,
        },
        res1: res_block(get, &format!("{p}.resnets.1"), c, c)?,
    })
}

fn down_block<T>(get: &mut Get<T>, cfg: &WanVaeConfig, i: usize) -> Result<DownBlock<T>> {
    let dims = cfg.encoder_dims();
    let (p, cout) = (format!("encoder.down_blocks.{i}"), dims[i + 1]);
    let mut cin = dims[i];
    let mut resnets = Vec::with_capacity(cfg.num_res_blocks);
    for j in 0..cfg.num_res_blocks {
        resnets.push(res_block(get, &format!("{p}.resnets.{j}"), cin, cout)?);
        cin = cout;
    }
    let downsampler = if cfg.downsamples(i) {
        let d = format!("{p}.downsampler");
        Some(Resample {
            conv: conv(get, &format!("{d}.resample.1"), cout, &[cout, 3, 3])?,
            time_conv: if cfg.down_factor_t(i) == 2 {
                Some(conv(
                    get,
                    &format!("{d}.time_conv"),
                    cout,
                    &[cout, 3, 1, 1],
                )?)
            } else {
                None
            },
        })
    } else {
        None
    };
    Ok(DownBlock {
        resnets,
        downsampler,
    })
}

fn up_block<T>(get: &mut Get<T>, cfg: &WanVaeConfig, i: usize) -> Result<UpBlock<T>> {
    let dims = cfg.decoder_dims();
    let (p, cout) = (format!("decoder.up_blocks.{i}"), dims[i + 1]);
    let mut cin = dims[i];
    let mut resnets = Vec::with_capacity(cfg.num_res_blocks + 1);
    for j in 0..=cfg.num_res_blocks {
        resnets.push(res_block(get, &format!("{p}.resnets.{j}"), cin, cout)?);
        cin = cout;
    }
    let upsampler = if i + 1 < cfg.dim_mult.len() {
        let u = format!("{p}.upsampler");
        Some(Resample {
            conv: conv(get, &format!("{u}.resample.1"), cout, &[cout, 3, 3])?,
            time_conv: if cfg.up_factor_t(i) == 2 {
                Some(conv(
                    get,
                    &format!("{u}.time_conv"),
                    2 * cout,
                    &[cout, 3, 1, 1],
                )?)
            } else {
                None
            },
        })
    } else {
        None
    };
    Ok(UpBlock { resnets, upsampler })
}

/// The encoder's tensors (and `quant_conv`), in module order.
pub fn build_encoder<T>(
    cfg: &WanVaeConfig,
    get: &mut impl FnMut(&str, &[usize]) -> Result<T>,
) -> Result<EncoderWeights<T>> {
    let get: &mut Get<T> = get;
    let dims = cfg.encoder_dims();
    let c = *dims.last().unwrap_or(&cfg.base_dim);
    let z2 = 2 * cfg.z_dim;
    let conv_in = conv(get, "encoder.conv_in", dims[0], &[cfg.in_channels, 3, 3, 3])?;
    let down_blocks = (0..cfg.dim_mult.len())
        .map(|i| down_block(get, cfg, i))
        .collect::<Result<_>>()?;
    Ok(EncoderWeights {
        conv_in,
        down_blocks,
        mid: mid_block(get, "encoder.mid_block", c)?,
        norm_out: get("encoder.norm_out.gamma", &[c, 1, 1, 1])?,
        conv_out: conv(get, "encoder.conv_out", z2, &[c, 3, 3, 3])?,
        quant_conv: conv(get, "quant_conv", z2, &[z2, 1, 1, 1])?,
    })
}

/// The decoder's tensors (`post_quant_conv` first), in module order.
pub fn build_decoder<T>(
    cfg: &WanVaeConfig,
    get: &mut impl FnMut(&str, &[usize]) -> Result<T>,
) -> Result<DecoderWeights<T>> {
    let get: &mut Get<T> = get;
    let dims = cfg.decoder_dims();
    let z = cfg.z_dim;
    let post_quant_conv = conv(get, "post_quant_conv", z, &[z, 1, 1, 1])?;
    let conv_in = conv(get, "decoder.conv_in", dims[0], &[z, 3, 3, 3])?;
    let mid = mid_block(get, "decoder.mid_block", dims[0])?;
    let up_blocks = (0..cfg.dim_mult.len())
        .map(|i| up_block(get, cfg, i))
        .collect::<Result<_>>()?;
    let c = *dims.last().unwrap_or(&cfg.decoder_base_dim);
    Ok(DecoderWeights {
        post_quant_conv,
        conv_in,
        mid,
        up_blocks,
        norm_out: get("decoder.norm_out.gamma", &[c, 1, 1, 1])?,
        conv_out: conv(get, "decoder.conv_out", cfg.out_channels, &[c, 3, 3, 3])?,
    })
}

/// All tensors: [`build_encoder`] then [`build_decoder`].
pub fn build<T>(
    cfg: &WanVaeConfig,
    get: &mut impl FnMut(&str, &[usize]) -> Result<T>,
) -> Result<WanVaeWeights<T>> {
    Ok(WanVaeWeights {
        encoder: build_encoder(cfg, get)?,
        decoder: build_decoder(cfg, get)?,
    })
}

/// Every tensor `(name, shape)` a config implies, in [`build`] order.
pub fn schema(cfg: &WanVaeConfig) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    let mut get = |name: &str, shape: &[usize]| {
        out.push((name.to_string(), shape.to_vec()));
        Ok(())
    };
    // A recording `get` never fails.
    let _ = build(cfg, &mut get);
    out
}

/// Total parameters of the encoder (incl. `quant_conv`) and of the decoder
/// (incl. `post_quant_conv`).
pub fn param_counts(cfg: &WanVaeConfig) -> (usize, usize) {
    let mut n = 0usize;
    let mut count = |_: &str, shape: &[usize]| {
        n += shape.iter().product::<usize>();
        Ok(())
    };
    let _ = build_encoder(cfg, &mut count);
    let enc = n;
    n = 0;
    let mut count = |_: &str, shape: &[usize]| {
        n += shape.iter().product::<usize>();
        Ok(())
    };
    let _ = build_decoder(cfg, &mut count);
    (enc, n)
}

pub use crate::files::checkpoint::TensorInfo;

/// What the schema is called in errors.
const SCHEMA: &str = "the Wan VAE config's schema";

/// An open, checked diffusers `AutoencoderKLWan` directory (`config.json`
/// and `diffusion_pytorch_model.safetensors`, or shards listed by its
/// index), read by the shared [`crate::files::checkpoint`] reader: only
/// headers are read on open; tensors are read one at a time.
#[derive(Debug)]
pub struct VaeDir {
    dir: PathBuf,
    config: WanVaeConfig,
    ckpt: files::Checkpoint,
}

/// Check a parsed header against `cfg`'s [`schema`] (`path` names the file
/// in errors): every schema tensor present with its shape and a float dtype,
/// nothing else. No file access.
pub fn check_header(path: &Path, cfg: &WanVaeConfig, header: &Header) -> Result<Vec<TensorInfo>> {
    let expected = schema(cfg);
    let headers = std::slice::from_ref(header);
    files::check_headers(path, headers, None, &vae_schema(&expected))
}

/// The VAE schema of `expected` for the shared reader.
fn vae_schema(expected: &[(String, Vec<usize>)]) -> files::Schema<'_> {
    files::Schema {
        tensors: expected,
        ignored: &[],
        name: SCHEMA,
    }
}

impl VaeDir {
    /// Open `dir`: read and validate `config.json`, read the weights file's
    /// header(s) and check every tensor against the config's [`schema`].
    pub fn open(dir: impl AsRef<Path>) -> Result<VaeDir> {
        let dir = dir.as_ref();
        let config = WanVaeConfig::load(&dir.join("config.json"))?;
        Self::open_with(dir, config)
    }

    /// [`VaeDir::open`] with a config given instead of `config.json`.
    pub fn open_with(dir: impl AsRef<Path>, config: WanVaeConfig) -> Result<VaeDir> {
        let dir = dir.as_ref();
        config.validate()?;
        let what = "a diffusers AutoencoderKLWan directory";
        let shards = files::Shards::dir(dir, WEIGHTS_FILE, INDEX_FILE, what)?;
        let expected = schema(&config);
        let ckpt = shards.check(&vae_schema(&expected))?;
        Ok(VaeDir {
            dir: dir.to_path_buf(),
            config,
            ckpt,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The weights file (a sharded VAE: its directory).
    pub fn path(&self) -> &Path {
        self.ckpt.label()
    }

    pub fn config(&self) -> &WanVaeConfig {
        &self.config
    }
}

/// The shared reader: `tensors()` (in [`schema`] order), `info(name)`,
/// `read_bytes(name)`, `read_f32(name)`, `host_get()` (a host `get` for
/// [`build`] and its halves).
impl std::ops::Deref for VaeDir {
    type Target = files::Checkpoint;

    fn deref(&self) -> &files::Checkpoint {
        &self.ckpt
    }
}

/// The CPU references' weights.
pub type HostWeights = WanVaeWeights<HostTensor>;

/// Read every tensor into host f32 tensors (test-sized VAEs; TI2V-5B's is
/// ~2.8 GB at f32).
pub fn load_host(vae: &VaeDir) -> Result<HostWeights> {
    build(vae.config(), &mut vae.host_get())
}

/// Only the encoder's tensors.
pub fn load_host_encoder(vae: &VaeDir) -> Result<EncoderWeights<HostTensor>> {
    build_encoder(vae.config(), &mut vae.host_get())
}

/// Only the decoder's tensors.
pub fn load_host_decoder(vae: &VaeDir) -> Result<DecoderWeights<HostTensor>> {
    build_decoder(vae.config(), &mut vae.host_get())
}
