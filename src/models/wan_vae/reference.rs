//! The plain CPU reference of the Wan2.2 VAE encoder for one image, the
//! parity target of the GPU encoder (tests/wan_vae_reference.rs checks it
//! against diffusers).
//!
//! One frame is the first causal chunk: every causal 3x3x3 convolution pads
//! two zero frames in front, so only its last temporal tap `weight[:, :, 2]`
//! meets data and the network is 2D ([`conv2d`] reads that tap); the
//! `time_conv` of a temporal downsampler is skipped on the first chunk (it
//! only fills the cache), and the `AvgDown3D` shortcut's temporal factor 2
//! pads one zero frame in front. For an image `x [3, H, W]` in [-1, 1]:
//!
//! ```text
//! x0  = patchify(x)                      [3 p^2, H/p, W/p], channel c*p^2 + pw*p + ph
//! h   = conv_in(x0)                      3x3 pad 1
//! for level i:  s = avg_down_i(h)        (parameter-free shortcut)
//!               h = res_{i,j}(h) ...     j < num_res_blocks
//!               h = down_i(h)            ZeroPad2d(0, 1, 0, 1) + 3x3 stride 2 (not the last level)
//!               h = h + s
//! h   = res1(attn(res0(h)))              mid block
//! h   = conv_out(silu(norm_out(h)))      3x3 pad 1, C -> 2z
//! mu  = quant_conv(h)[0..z]              1x1
//! cond_latent = (mu - latents_mean) / latents_std
//! ```
//!
//! with `res(x) = shortcut(x) + conv2(silu(norm2(conv1(silu(norm1(x))))))`,
//! `norm(x)[c] = x[c] / max(||x[:]||_2, 1e-12) * sqrt(C) * gamma[c]` over the
//! channels of each pixel (`F.normalize(dim=1)`), and `attn(x) = x +
//! proj(softmax(q k^T / sqrt(C)) v)` with `q, k, v` the three `C`-channel
//! thirds of `to_qkv(norm(x))`, one head over the `h * w` pixels.
//!
//! Everything is f32 (like diffusers) with f64 only inside the norm and
//! softmax reductions.

use super::config::WanVaeConfig;
use super::weights::{Attention, Conv, DownBlock, EncoderWeights, HostTensor, MidBlock, ResBlock};
use crate::images::Rgb8;
use crate::{Error, Result};

/// One frame's feature map `[c, h, w]`, channel-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl Feature {
    pub fn zeros(c: usize, h: usize, w: usize) -> Feature {
        Feature {
            c,
            h,
            w,
            data: vec![0.0; c * h * w],
        }
    }

    /// Wrap `data` (length checked).
    pub fn new(c: usize, h: usize, w: usize, data: Vec<f32>) -> Result<Feature> {
        if data.len() != c * h * w {
            return Err(Error::shape(
                "wan vae",
                "feature",
                format!("[{c}, {h}, {w}] ({} values)", c * h * w),
                &[data.len()],
            ));
        }
        Ok(Feature { c, h, w, data })
    }

    /// Channel `k`'s plane.
    pub fn plane(&self, k: usize) -> &[f32] {
        &self.data[k * self.h * self.w..(k + 1) * self.h * self.w]
    }

    /// The first `n` channels.
    pub fn channels(&self, n: usize) -> Feature {
        let n = n.min(self.c);
        Feature {
            c: n,
            h: self.h,
            w: self.w,
            data: self.data[..n * self.h * self.w].to_vec(),
        }
    }

    fn add(mut self, other: &Feature) -> Feature {
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a += b;
        }
        self
    }
}

/// Zero padding `[top, left, bottom, right]`.
pub type Pad = [usize; 4];

/// "Same" padding of a 3x3 convolution.
pub const PAD1: Pad = [1, 1, 1, 1];
/// `ZeroPad2d((0, 1, 0, 1))` of the stride-2 downsampler.
pub const PAD_DOWN: Pad = [0, 0, 1, 1];

/// 2x2 (generally p x p) patchify of an image `[c, H, W]`:
/// `out[c p^2 + pw p + ph][y][x] = img[c][y p + ph][x p + pw]` (diffusers'
/// `permute(0, 1, 6, 4, 2, 3, 5)`: the column offset is the slower index).
pub fn patchify(img: &Feature, p: usize) -> Result<Feature> {
    if p == 0 || img.h % p != 0 || img.w % p != 0 {
        return Err(Error::arg(
            "wan vae patchify",
            "image",
            format!("{}x{} is not a multiple of patch_size {p}", img.h, img.w),
        ));
    }
    let (h, w) = (img.h / p, img.w / p);
    let mut out = Feature::zeros(img.c * p * p, h, w);
    for c in 0..img.c {
        for pw in 0..p {
            for ph in 0..p {
                let k = c * p * p + pw * p + ph;
                for y in 0..h {
                    for x in 0..w {
                        out.data[(k * h + y) * w + x] =
                            img.data[(c * img.h + y * p + ph) * img.w + x * p + pw];
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The 2D kernel `[out, in, kh, kw]` of a conv weight: a 4-D weight as is, a
/// causal 5-D `[out, in, kt, kh, kw]` its last temporal tap (the one that
/// meets the frame; the others meet the zero causal padding).
pub fn last_tap(weight: &HostTensor) -> Result<(usize, usize, usize, usize, Vec<f32>)> {
    match weight.shape[..] {
        [o, i, kh, kw] => Ok((o, i, kh, kw, weight.data.clone())),
        [o, i, kt, kh, kw] if kt > 0 => {
            let tap = kh * kw;
            let mut out = Vec::with_capacity(o * i * tap);
            for oi in 0..o * i {
                let base = (oi * kt + kt - 1) * tap;
                out.extend_from_slice(&weight.data[base..base + tap]);
            }
            Ok((o, i, kh, kw, out))
        }
        _ => Err(Error::shape(
            "wan vae conv",
            "weight",
            "[out, in, kh, kw] or [out, in, kt, kh, kw]",
            &weight.shape,
        )),
    }
}

/// `y[o] = b[o] + sum_{i, dy, dx} w[o, i, dy, dx] * xpad[i, s y + dy, s x + dx]`,
/// `xpad` = `x` zero-padded by `pad`; output side `(H + top + bottom - kh) / s + 1`.
pub fn conv2d(x: &Feature, conv: &Conv<HostTensor>, stride: usize, pad: Pad) -> Result<Feature> {
    let (o, i, kh, kw, w) = last_tap(&conv.weight)?;
    if i != x.c || conv.bias.data.len() != o || stride == 0 {
        return Err(Error::shape(
            "wan vae conv",
            "input",
            format!("[{i}, h, w] (weight {:?})", conv.weight.shape),
            &[x.c, x.h, x.w],
        ));
    }
    let [top, left, bottom, right] = pad;
    let (hp, wp) = (x.h + top + bottom, x.w + left + right);
    if hp < kh || wp < kw {
        return Err(Error::shape(
            "wan vae conv",
            "input",
            format!("at least {kh}x{kw} after padding"),
            &[x.c, x.h, x.w],
        ));
    }
    let (oh, ow) = ((hp - kh) / stride + 1, (wp - kw) / stride + 1);
    let mut out = Feature::zeros(o, oh, ow);
    for oc in 0..o {
        let plane = &mut out.data[oc * oh * ow..(oc + 1) * oh * ow];
        plane.fill(conv.bias.data[oc]);
        for ic in 0..i {
            let src = x.plane(ic);
            for dy in 0..kh {
                for dx in 0..kw {
                    let wv = w[((oc * i + ic) * kh + dy) * kw + dx];
                    for y in 0..oh {
                        // padded row s*y + dy = source row + top
                        let Some(sy) = (stride * y + dy).checked_sub(top).filter(|&r| r < x.h)
                        else {
                            continue;
                        };
                        let row = &src[sy * x.w..(sy + 1) * x.w];
                        let dst = &mut plane[y * ow..(y + 1) * ow];
                        for (xo, d) in dst.iter_mut().enumerate() {
                            if let Some(sx) =
                                (stride * xo + dx).checked_sub(left).filter(|&c| c < x.w)
                            {
                                *d += wv * row[sx];
                            }
                        }
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Channel RMS norm `x[c] / max(||x||, 1e-12) * sqrt(C) * gamma[c]` per pixel
/// (`gamma` `[C, 1, 1(, 1)]`).
pub fn rms_norm(x: &Feature, gamma: &HostTensor) -> Result<Feature> {
    if gamma.data.len() != x.c {
        return Err(Error::shape(
            "wan vae rms norm",
            "gamma",
            format!("[{}, 1, 1(, 1)]", x.c),
            &gamma.shape,
        ));
    }
    let hw = x.h * x.w;
    let scale = (x.c as f64).sqrt();
    let mut out = x.clone();
    for p in 0..hw {
        let ss: f64 = (0..x.c).map(|k| (x.data[k * hw + p] as f64).powi(2)).sum();
        let inv = scale / ss.sqrt().max(1e-12);
        for k in 0..x.c {
            out.data[k * hw + p] = (x.data[k * hw + p] as f64 * inv) as f32 * gamma.data[k];
        }
    }
    Ok(out)
}

/// `x * sigmoid(x)`.
pub fn silu(mut x: Feature) -> Feature {
    for v in &mut x.data {
        *v /= 1.0 + (-*v).exp();
    }
    x
}

/// `WanResidualBlock` on one frame.
pub fn res_block(x: &Feature, r: &ResBlock<HostTensor>) -> Result<Feature> {
    let h = match &r.shortcut {
        Some(s) => conv2d(x, s, 1, [0; 4])?,
        None => x.clone(),
    };
    let y = conv2d(&silu(rms_norm(x, &r.norm1)?), &r.conv1, 1, PAD1)?;
    let y = conv2d(&silu(rms_norm(&y, &r.norm2)?), &r.conv2, 1, PAD1)?;
    Ok(y.add(&h))
}

/// `WanAttentionBlock` on one frame: one head of width C over the h*w pixels.
pub fn attention(x: &Feature, a: &Attention<HostTensor>) -> Result<Feature> {
    let (c, n) = (x.c, x.h * x.w);
    let qkv = conv2d(&rms_norm(x, &a.norm)?, &a.to_qkv, 1, [0; 4])?;
    let at = |t: usize, ch: usize, p: usize| qkv.data[(t * c + ch) * n + p];
    let scale = 1.0 / (c as f64).sqrt();
    let mut o = Feature::zeros(c, x.h, x.w);
    let mut s = vec![0f64; n];
    for i in 0..n {
        for (j, sj) in s.iter_mut().enumerate() {
            *sj = (0..c)
                .map(|ch| at(0, ch, i) as f64 * at(1, ch, j) as f64)
                .sum::<f64>()
                * scale;
        }
        let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let mut z = 0.0;
        for sj in s.iter_mut() {
            *sj = (*sj - m).exp();
            z += *sj;
        }
        for ch in 0..c {
            let v: f64 = s
                .iter()
                .enumerate()
                .map(|(j, p)| p * at(2, ch, j) as f64)
                .sum();
            o.data[ch * n + i] = (v / z) as f32;
        }
    }
    Ok(conv2d(&o, &a.proj, 1, [0; 4])?.add(x))
}

/// `WanMidBlock`: res, attention, res.
pub fn mid_block(x: &Feature, m: &MidBlock<HostTensor>) -> Result<Feature> {
    let x = res_block(x, &m.res0)?;
    let x = attention(&x, &m.attn)?;
    res_block(&x, &m.res1)
}

/// `AvgDown3D(cin, cout, factor_t, factor_s)` on one frame: space-to-channel
/// by `fs` (time by `ft`, the missing earlier frames being the zero pad), then
/// the mean of each group of `cin ft fs^2 / cout` consecutive channels.
/// Extended channel `k = c ft fs^2 + t fs^2 + sh fs + sw` holds
/// `x[c][fs y + sh][fs x + sw]` for `t = ft - 1` and 0 otherwise.
pub fn avg_down(x: &Feature, cout: usize, ft: usize, fs: usize) -> Result<Feature> {
    let factor = ft * fs * fs;
    if cout == 0 || (x.c * factor) % cout != 0 || x.h % fs != 0 || x.w % fs != 0 {
        return Err(Error::shape(
            "wan vae avg_down",
            "input",
            format!("channels x {factor} a multiple of {cout}, sides multiples of {fs}"),
            &[x.c, x.h, x.w],
        ));
    }
    let group = x.c * factor / cout;
    let (h, w) = (x.h / fs, x.w / fs);
    let mut out = Feature::zeros(cout, h, w);
    let inv = 1.0 / group as f32;
    for o in 0..cout {
        for k in o * group..(o + 1) * group {
            let (c, rem) = (k / factor, k % factor);
            let (t, sh, sw) = (rem / (fs * fs), (rem / fs) % fs, rem % fs);
            if t != ft - 1 {
                continue;
            }
            for y in 0..h {
                for xx in 0..w {
                    out.data[(o * h + y) * w + xx] +=
                        x.data[(c * x.h + fs * y + sh) * x.w + fs * xx + sw];
                }
            }
        }
        for v in &mut out.data[o * h * w..(o + 1) * h * w] {
            *v *= inv;
        }
    }
    Ok(out)
}

/// One `WanResidualDownBlock` (level `i`) on the first chunk.
pub fn down_block(
    x: &Feature,
    b: &DownBlock<HostTensor>,
    cfg: &WanVaeConfig,
    i: usize,
) -> Result<Feature> {
    let cout = cfg.encoder_dims()[i + 1];
    let shortcut = avg_down(x, cout, cfg.down_factor_t(i), cfg.down_factor_s(i))?;
    let mut h = x.clone();
    for r in &b.resnets {
        h = res_block(&h, r)?;
    }
    if let Some(d) = &b.downsampler {
        // time_conv only fills the causal cache on the first chunk.
        h = conv2d(&h, &d.conv, 2, PAD_DOWN)?;
    }
    Ok(h.add(&shortcut))
}

/// The encoder's intermediate results, named like the fixtures'
/// `expected.safetensors` keys.
#[derive(Debug, Clone, PartialEq)]
pub struct EncodeTrace {
    /// `enc.patchify`.
    pub patchify: Feature,
    /// `enc.conv_in`.
    pub conv_in: Feature,
    /// `enc.down.{i}`.
    pub down: Vec<Feature>,
    /// `enc.mid`.
    pub mid: Feature,
    /// `enc.out`: before `quant_conv`, `2 z` channels.
    pub out: Feature,
    /// `enc.quant`: after `quant_conv`.
    pub quant: Feature,
    /// `mu`: the first `z` channels of `quant`.
    pub mu: Feature,
    /// `cond_latent = (mu - latents_mean) / latents_std`.
    pub cond_latent: Feature,
}

/// The image `[3, H, W]` (values in [-1, 1]) as a feature, checking its size
/// against the config's spatial factor.
pub fn image_feature(cfg: &WanVaeConfig, h: usize, w: usize, data: Vec<f32>) -> Result<Feature> {
    cfg.latent_hw(h, w)?;
    let channels = cfg.in_channels / (cfg.patch_size * cfg.patch_size);
    Feature::new(channels, h, w, data)
}

/// An 8-bit RGB image as the encoder's input `[3, H, W]`:
/// `x = v / 127.5 - 1` in f32 (so 0 -> -1, 255 -> 1), checking its size.
pub fn image_from_rgb8(cfg: &WanVaeConfig, img: &Rgb8) -> Result<Feature> {
    let (h, w) = (img.height, img.width);
    let mut data = vec![0f32; 3 * h * w];
    for (p, px) in img.data.chunks_exact(3).enumerate() {
        for (c, &v) in px.iter().enumerate() {
            data[c * h * w + p] = v as f32 / 127.5 - 1.0;
        }
    }
    image_feature(cfg, h, w, data)
}

/// Encode one image (module docs), keeping every intermediate.
pub fn encode_trace(
    cfg: &WanVaeConfig,
    wt: &EncoderWeights<HostTensor>,
    image: &Feature,
) -> Result<EncodeTrace> {
    cfg.latent_hw(image.h, image.w)?;
    let patchify = patchify(image, cfg.patch_size)?;
    let conv_in = conv2d(&patchify, &wt.conv_in, 1, PAD1)?;
    let mut down = Vec::with_capacity(wt.down_blocks.len());
    let mut h = conv_in.clone();
    for (i, b) in wt.down_blocks.iter().enumerate() {
        h = down_block(&h, b, cfg, i)?;
        down.push(h.clone());
    }
    let mid = mid_block(&h, &wt.mid)?;
    let out = conv2d(&silu(rms_norm(&mid, &wt.norm_out)?), &wt.conv_out, 1, PAD1)?;
    let quant = conv2d(&out, &wt.quant_conv, 1, [0; 4])?;
    let mu = quant.channels(cfg.z_dim);
    let cond_latent = normalize_latent(cfg, &mu)?;
    Ok(EncodeTrace {
        patchify,
        conv_in,
        down,
        mid,
        out,
        quant,
        mu,
        cond_latent,
    })
}

/// `(mu - latents_mean) / latents_std` per channel.
pub fn normalize_latent(cfg: &WanVaeConfig, mu: &Feature) -> Result<Feature> {
    if mu.c != cfg.z_dim || cfg.latents_mean.len() != mu.c || cfg.latents_std.len() != mu.c {
        return Err(Error::shape(
            "wan vae normalize",
            "mu",
            format!("[{}, h, w] with {} latent statistics", cfg.z_dim, cfg.z_dim),
            &[mu.c, mu.h, mu.w],
        ));
    }
    let hw = mu.h * mu.w;
    let mut out = mu.clone();
    for k in 0..mu.c {
        let (m, s) = (cfg.latents_mean[k] as f32, cfg.latents_std[k] as f32);
        for v in &mut out.data[k * hw..(k + 1) * hw] {
            *v = (*v - m) / s;
        }
    }
    Ok(out)
}

/// The normalised condition latent `[z, H/16, W/16]` of one image.
pub fn encode(
    cfg: &WanVaeConfig,
    wt: &EncoderWeights<HostTensor>,
    image: &Feature,
) -> Result<Feature> {
    Ok(encode_trace(cfg, wt, image)?.cond_latent)
}
