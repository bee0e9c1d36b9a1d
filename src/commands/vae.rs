//! `ewam vae encode` (a camera image to the condition latent) and `ewam vae
//! decode` (latents to PNG frames), and the PNG writers the commands share.

use clap::Subcommand;
use std::path::{Path, PathBuf};

use super::common::*;
use crate::bundle::check_vae_fits;
use crate::context::{AdapterChoice, Context};
use crate::files::arrays::{read_arrays, write_arrays, Array, Arrays};
use crate::images::Rgb8;
use crate::models::ewam::WeightFile;
use crate::{Error, Result};

/// `ewam vae ...`.
#[derive(Subcommand, Debug, Clone)]
pub enum VaeCommand {
    /// Encode one image (resized to the canvas when its size differs) as one
    /// causal first frame; writes `video.cond_latent`.
    Encode(VaeEncodeArgs),
    /// Decode a latent (`video.future_latent`, else `video.cond_latent`, of
    /// one sample) to frames: writes `frame_000.png`, ... into --out.
    Decode(VaeDecodeArgs),
}

/// Arguments of `ewam vae decode`.
#[derive(clap::Args, Debug, Clone)]
pub struct VaeDecodeArgs {
    /// A diffusers `AutoencoderKLWan` directory (config.json,
    /// diffusion_pytorch_model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub vae: PathBuf,
    /// A safetensors arrays file holding a normalised latent `[B, z, T, h,
    /// w]` (f32): an `ewam infer` output or an `ewam vae encode` one.
    #[arg(long, value_name = "FILE")]
    pub latent: PathBuf,
    /// Which array to decode; default `video.future_latent` if present,
    /// else `video.cond_latent`.
    #[arg(long, value_name = "NAME")]
    pub key: Option<String>,
    /// Which sample of the batch to decode.
    #[arg(long, default_value_t = 0)]
    pub sample: usize,
    /// Directory for the frames (created if missing; its parent must exist).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Also write the frames unquantised: f32 `video.frames [1, 3, F, H,
    /// W]` in [-1, 1] (safetensors).
    #[arg(long, value_name = "FILE")]
    pub arrays: Option<PathBuf>,
    /// Replace existing regular files `frame_NNN.png` in --out (and --arrays).
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `ewam vae encode`.
#[derive(clap::Args, Debug, Clone)]
pub struct VaeEncodeArgs {
    /// A diffusers `AutoencoderKLWan` directory (config.json,
    /// diffusion_pytorch_model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub vae: PathBuf,
    /// Camera image (PNG or JPEG).
    #[arg(long, value_name = "FILE")]
    pub image: PathBuf,
    /// Canvas height and width (multiples of 16); default: the canvas of
    /// --weights, else the image's own size.
    #[arg(long, requires = "width", conflicts_with = "weights")]
    pub height: Option<usize>,
    #[arg(long, requires = "height", conflicts_with = "weights")]
    pub width: Option<usize>,
    /// A policy whose canvas (16 x latent_height, 16 x latent_width) and
    /// latent channels the latent is for.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Outputs file (safetensors).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out.
    #[arg(long)]
    pub force: bool,
}

/// `ewam vae encode`: the image, resized to the canvas when its size
/// differs (Catmull-Rom), in [-1, 1], through the VAE encoder on the GPU as
/// one causal first frame; writes `video.cond_latent [1, z, 1, H/16, W/16]`.
pub fn encode(choice: &AdapterChoice, a: &VaeEncodeArgs) -> Result<()> {
    use crate::models::wan_vae::{config::WanVaeConfig, engine::VaeEncoder};
    let vae_files = crate::bundle::dir_files(&a.vae);
    let mut inputs: Vec<(&str, &Path)> = vec![("--image", a.image.as_path())];
    if let Some(w) = &a.weights {
        inputs.push(("--weights", w.as_path()));
    }
    inputs.extend(vae_files.iter().map(|f| ("--vae", f.as_path())));
    check_out("vae encode", "--out", &a.out, a.force, &inputs)?;
    let img = Rgb8::from_file(&a.image)?;
    let ctx = Context::with_choice(choice)?;
    let enc = VaeEncoder::open(&ctx, &a.vae)?;
    let (h, w) = match (&a.weights, a.height.zip(a.width)) {
        (Some(wf), _) => {
            let cfg = WeightFile::open(wf)?.config().clone();
            check_vae_fits(&cfg, &enc.cfg, &a.vae)?;
            crate::bundle::canvas(&cfg, &enc.cfg)
        }
        (None, Some(hw)) => hw,
        (None, None) => (img.height, img.width),
    };
    let start = std::time::Instant::now();
    let arrays = encode_image(&ctx, &enc, &img, (h, w))?;
    let (z, (lh, lw)) = (enc.cfg.z_dim, WanVaeConfig::latent_hw(&enc.cfg, h, w)?);
    write_arrays(&a.out, &arrays, &Default::default())?;
    eprintln!(
        "wrote {} (video.cond_latent [1, {z}, 1, {lh}, {lw}] of a {h} x {w} canvas, GPU in {:.2} s)",
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `img` resized to a `height x width` canvas (Catmull-Rom, when its size
/// differs) through the encoder `enc` on the GPU: `video.cond_latent [1, z,
/// 1, height/16, width/16]`, checked finite (also `import ewam`'s
/// `vae_encode`).
pub fn encode_image(
    ctx: &Context,
    enc: &crate::models::wan_vae::engine::VaeEncoder,
    img: &Rgb8,
    (h, w): (usize, usize),
) -> Result<Arrays> {
    use crate::models::wan_vae::config::WanVaeConfig;
    let x = crate::images::canvas_image(&enc.cfg, img, h, w)?;
    let out = enc.encode(ctx, &x)?;
    crate::math::check_finite(
        "ewam vae encode",
        "video.cond_latent",
        &out.cond_latent.data,
    )?;
    let (z, (lh, lw)) = (enc.cfg.z_dim, WanVaeConfig::latent_hw(&enc.cfg, h, w)?);
    let mut arrays = Arrays::new();
    arrays.insert(
        "video.cond_latent".into(),
        Array::f32(&[1, z, 1, lh, lw], out.cond_latent.data.clone()),
    );
    Ok(arrays)
}

/// The latent keys `ewam vae decode` reads by default, in order of preference.
pub const DECODE_KEYS: [&str; 2] = ["video.future_latent", "video.cond_latent"];

/// `ewam vae decode`: one sample of a normalised latent `[B, z, T, h, w]`
/// (`--key`, else `video.future_latent`, else `video.cond_latent`) through
/// the VAE decoder on the GPU (diffusers' causal chunking), written as
/// `frame_000.png` ... (`1 + 4 (T - 1)` frames for Wan2.2) into `--out`,
/// and with `--arrays` the f32 frames `video.frames [1, 3, F, H, W]`.
pub fn decode(choice: &AdapterChoice, a: &VaeDecodeArgs) -> Result<()> {
    use crate::models::wan_vae::{config::WanVaeConfig, engine};
    let command = "vae decode";
    let arrays = read_arrays(&a.latent)?;
    let label = a.latent.display().to_string();
    let key = match &a.key {
        Some(k) => k.as_str(),
        None => DECODE_KEYS
            .into_iter()
            .find(|k| arrays.contains_key(*k))
            .ok_or_else(|| {
                let have: Vec<&str> = arrays.keys().map(String::as_str).collect();
                Error::arg(
                    command,
                    "--latent",
                    format!("{label} has neither {DECODE_KEYS:?} (it has {have:?}); pass --key"),
                )
            })?,
    };
    let arr = arrays
        .get(key)
        .ok_or_else(|| Error::arg(command, "--key", format!("{label} has no `{key}`")))?;
    let data = arr.as_f32().ok_or_else(|| {
        Error::arg(
            command,
            "--latent",
            format!("{label}: `{key}` is {}, not F32", arr.data.dtype()),
        )
    })?;
    let &[b, z, t, h, w] = arr.shape.as_slice() else {
        return Err(Error::shape(command, key, "[B, z, T, h, w]", &arr.shape));
    };
    if a.sample >= b {
        return Err(Error::arg(
            command,
            "--sample",
            format!(
                "{} is not below the batch of {b} in `{key}` {:?}",
                a.sample, arr.shape
            ),
        ));
    }
    let cfg = WanVaeConfig::load(&a.vae.join("config.json"))?;
    // The latent's shape before any device work (a wrong file fails fast).
    if z != cfg.z_dim || t == 0 || h == 0 || w == 0 {
        return Err(Error::shape(
            command,
            key,
            format!(
                "[B, {} (the VAE's z_dim), T >= 1, h >= 1, w >= 1]",
                cfg.z_dim
            ),
            &arr.shape,
        ));
    }
    let names = frame_names(engine::out_frames(&cfg, t));
    let vae_files = crate::bundle::dir_files(&a.vae);
    let mut inputs: Vec<(&str, &Path)> = vec![("--latent", a.latent.as_path())];
    inputs.extend(vae_files.iter().map(|f| ("--vae", f.as_path())));
    crate::files::outfile::check(&crate::files::outfile::Output {
        command,
        flag: "--out",
        target: crate::files::outfile::Target::Dir(&a.out, &names),
        force: a.force,
        inputs: &inputs,
    })?;
    if let Some(path) = &a.arrays {
        crate::files::outfile::check(&crate::files::outfile::Output {
            command,
            flag: "--arrays",
            target: crate::files::outfile::Target::File(path),
            force: a.force,
            inputs: &inputs,
        })?;
        crate::files::outfile::check_apart(
            command,
            &[
                ("--out", crate::files::outfile::Target::Dir(&a.out, &names)),
                ("--arrays", crate::files::outfile::Target::File(path)),
            ],
        )?;
    }
    let ctx = Context::with_choice(choice)?;
    let dec = engine::VaeDecoder::open(&ctx, &a.vae)?;
    let n = z * t * h * w;
    let sample = &data[a.sample * n..(a.sample + 1) * n];
    let start = std::time::Instant::now();
    dec.plan(&ctx, h, w)?;
    let plan_secs = start.elapsed().as_secs_f64();
    let start = std::time::Instant::now();
    let frames = dec.decode(&ctx, sample, [z, t, h, w])?;
    crate::math::check_finite("ewam vae decode", "video.frames", &frames.to_cthw())?;
    let secs = start.elapsed().as_secs_f64();
    let mut written = write_frame_pngs(&a.out, &frames)?;
    if let Some(path) = &a.arrays {
        let shape = [1, frames.c, frames.t(), frames.h, frames.w];
        let mut arrays = Arrays::new();
        arrays.insert("video.frames".into(), Array::f32(&shape, frames.to_cthw()));
        write_arrays(path, &arrays, &Default::default())?;
        written.push(path.clone());
    }
    for p in &written {
        println!("{}", p.display());
    }
    eprintln!(
        "wrote {} frame{} of {} x {} into {} (`{key}` [{b}, {z}, {t}, {h}, {w}], sample {}; GPU plan {plan_secs:.2} s, decode {secs:.2} s)",
        frames.t(),
        if frames.t() == 1 { "" } else { "s" },
        frames.w,
        frames.h,
        a.out.display(),
        a.sample,
    );
    Ok(())
}

/// The file names of `n` decoded frames: `frame_000.png`, `frame_001.png`, ...
pub fn frame_names(n: usize) -> Vec<String> {
    (0..n).map(|i| format!("frame_{i:03}.png")).collect()
}

/// A value in [-1, 1] as an 8-bit level: `round((v / 2 + 0.5).clamp(0, 1)
/// * 255)`, ties to even (diffusers' `postprocess` + `numpy_to_pil`).
pub fn to_u8(v: f32) -> u8 {
    ((v / 2.0 + 0.5).clamp(0.0, 1.0) * 255.0).round_ties_even() as u8
}

/// Write `[height, width, 3]` RGB8 bytes as a PNG file at `path`, atomically.
fn write_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    use image::ImageEncoder;
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(
            rgb,
            width as u32,
            height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::File {
            path: path.to_path_buf(),
            message: format!("PNG encoding: {e}"),
        })?;
    crate::files::stfile::write_atomic(path, &png)
}

/// Write an image as a PNG file at `path`, atomically (whether an existing
/// file may be replaced is the caller's check).
pub fn write_rgb_png(path: &Path, image: &Rgb8) -> Result<()> {
    write_png(path, image.width, image.height, &image.data)
}

/// Write 3-channel frames (`[3, H, W]` each, values in [-1, 1]) as RGB8 PNG
/// files [`frame_names`] into `dir` (created if missing), each atomically;
/// returns the paths in frame order. Whether existing files may be replaced
/// is the caller's check ([`crate::files::outfile`]).
pub fn write_frame_pngs(
    dir: &Path,
    frames: &crate::models::wan_vae::decoder_ref::Clip,
) -> Result<Vec<PathBuf>> {
    if frames.c != 3 {
        return Err(Error::shape(
            "write frames",
            "frames",
            "[3, H, W] frames",
            &[frames.c, frames.h, frames.w],
        ));
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let hw = frames.h * frames.w;
    let mut written = Vec::with_capacity(frames.t());
    for (f, name) in frames.frames.iter().zip(frame_names(frames.t())) {
        let rgb: Vec<u8> = (0..hw)
            .flat_map(|p| (0..3).map(move |c| to_u8(f[c * hw + p])))
            .collect();
        let path = dir.join(name);
        write_png(&path, frames.w, frames.h, &rgb)?;
        written.push(path);
    }
    Ok(written)
}
