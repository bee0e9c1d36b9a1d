//! The commands that run the front end (SPEC section 11): `ewam vl` (images
//! and an instruction to the VL hidden states), `ewam infer --vl` (the
//! same, then the policy call, in one submission), `ewam infer --bundle`
//! (the VAE encoder, Qwen3-VL and the policy in one submission, optionally
//! the predicted future decoded to PNGs), `ewam vae encode` and `ewam vae
//! decode`, and the PNG writers they share.

use std::path::{Path, PathBuf};

use ewam_kernels::{Error, Result};

use crate::cli::{open, InferArgs, VaeDecodeArgs, VaeEncodeArgs, VlArgs, VlFiles};
use crate::context::AdapterChoice;
use crate::files::arrays::{read_arrays, write_arrays, Array, Arrays};
use crate::images::Rgb8;
use crate::models::ewam::call::CallOptions;
use crate::models::ewam::checkpoint::WeightFile;
use crate::models::ewam::config::Config;
use crate::models::ewam::{Engine, Front};
use crate::models::qwen3vl::config::Qwen3VlConfig;
use crate::models::qwen3vl::engine::{VlEngine, VlOutput};
use crate::PlanOptions;

/// `--image`/`--prompt` without `--vl` would be silently ignored: an error.
pub fn no_front_flags(command: &str, f: &VlFiles) -> Result<()> {
    if f.vl.is_none() && (!f.image.is_empty() || f.prompt.is_some()) {
        return Err(Error::arg(
            command,
            "--image/--prompt",
            "given without --vl (the Qwen3-VL checkpoint that reads them)",
        ));
    }
    Ok(())
}

/// The checkpoint, the decoded images and the instruction of `f`.
fn front_parts<'a>(command: &str, f: &'a VlFiles) -> Result<(&'a Path, Vec<Rgb8>, &'a str)> {
    let dir = f.vl.as_deref().ok_or_else(|| {
        Error::arg(
            command,
            "--vl",
            "required: the Qwen3-VL checkpoint directory",
        )
    })?;
    let prompt = f
        .prompt
        .as_deref()
        .ok_or_else(|| Error::arg(command, "--prompt", "required: the instruction"))?;
    let images = f
        .image
        .iter()
        .map(Rgb8::from_file)
        .collect::<Result<Vec<_>>>()?;
    Ok((dir, images, prompt))
}

/// SPEC section 11's arrays of one call: `vl.hidden [1, L, N, D]`,
/// `vl.image_mask [1, N]`, `vl.tokens [1, N]`.
pub fn vl_arrays(cfg: &Qwen3VlConfig, out: &VlOutput) -> Arrays {
    let (l, n, d) = (
        cfg.text.num_hidden_layers,
        out.tokens.len(),
        cfg.text.hidden_size,
    );
    let mut a = Arrays::new();
    a.insert(
        "vl.hidden".into(),
        Array::f32(&[1, l, n, d], out.hidden.clone()),
    );
    a.insert(
        "vl.image_mask".into(),
        Array::u8(&[1, n], out.image_mask.clone()),
    );
    a.insert(
        "vl.tokens".into(),
        Array::i32(&[1, n], out.tokens.iter().map(|&t| t as i32).collect()),
    );
    a
}

fn check_out(command: &str, out: &Path, force: bool, inputs: &[(&str, &Path)]) -> Result<()> {
    crate::files::outfile::check(&crate::files::outfile::Output {
        command,
        flag: "--out",
        target: crate::files::outfile::Target::File(out),
        force,
        inputs,
    })
}

/// The files a front end reads (the images and the `--vl` checkpoint's
/// files), which its outputs must never overwrite.
fn front_inputs(f: &VlFiles) -> Vec<(&'static str, PathBuf)> {
    let mut v: Vec<(&'static str, PathBuf)> =
        f.image.iter().map(|p| ("--image", p.clone())).collect();
    if let Some(dir) = &f.vl {
        v.extend(
            crate::bundle::dir_files(dir)
                .into_iter()
                .map(|p| ("--vl", p)),
        );
    }
    v
}

fn borrowed<'a>(v: &'a [(&'static str, PathBuf)]) -> Vec<(&'static str, &'a Path)> {
    v.iter().map(|(k, p)| (*k, p.as_path())).collect()
}

/// `ewam vl`.
pub fn vl_command(choice: &AdapterChoice, args: &VlArgs) -> Result<()> {
    let front = front_inputs(&args.front);
    check_out("vl", &args.out, args.force, &borrowed(&front))?;
    let (dir, images, prompt) = front_parts("vl", &args.front)?;
    let start = std::time::Instant::now();
    let (cfg, out) = if args.cpu {
        run_cpu(dir, &images, prompt)?
    } else {
        let ctx = open(choice)?;
        let engine = VlEngine::open(&ctx, dir, true)?;
        let req = engine.prepare(&images, prompt)?;
        (engine.cfg.clone(), engine.run(&ctx, &req)?)
    };
    write_arrays(&args.out, &vl_arrays(&cfg, &out), &Default::default())?;
    eprintln!(
        "wrote {} ({} tokens, {} image tokens, {} layers, {} in {:.2} s)",
        args.out.display(),
        out.tokens.len(),
        out.image_mask.iter().filter(|&&m| m == 1).count(),
        cfg.text.num_hidden_layers,
        if args.cpu { "CPU reference" } else { "GPU" },
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The CPU reference on a checkpoint directory: same preprocessing and
/// prompt as the GPU path.
pub fn run_cpu(dir: &Path, images: &[Rgb8], prompt: &str) -> Result<(Qwen3VlConfig, VlOutput)> {
    use crate::models::qwen3vl::{image, prompt::Tokenizer, reference, weights};
    let cfg = Qwen3VlConfig::load(&dir.join("config.json"))?;
    let icfg = image::ImageProcessorConfig::from_file(dir.join("preprocessor_config.json"))?;
    let tok = Tokenizer::from_file(dir.join("tokenizer.json"))?;
    let ck = weights::Checkpoint::open_with(dir, cfg.clone())?;
    let w = weights::load_host(&ck)?;
    let (pixels, grids) = image::preprocess_all(images, &icfg)?;
    let counts: Vec<usize> = grids
        .iter()
        .map(|&g| image::merged_tokens(g, cfg.vision.spatial_merge_size))
        .collect();
    let p = tok.prompt(prompt, &counts)?;
    let out = reference::forward(&w, &cfg, &p.ids, &pixels, &grids)?;
    let vl = VlOutput {
        hidden: out.hidden.concat(),
        tokens: p.ids.clone(),
        image_mask: p.image_mask.iter().map(|&m| u8::from(m)).collect(),
    };
    Ok((cfg, vl))
}

/// A bundle's parts must agree: the VL width and layer count against the
/// policy's `vl.dim` and `vl.source_layers`.
pub fn check_vl_fits(policy: &Config, vl: &Qwen3VlConfig, vl_dir: &Path) -> Result<()> {
    let t = &vl.text;
    for (what, got, want) in [
        ("text hidden_size", t.hidden_size, ("vl.dim", policy.vl.dim)),
        (
            "text num_hidden_layers",
            t.num_hidden_layers,
            ("vl.source_layers", policy.vl.source_layers),
        ),
    ] {
        if got != want.1 {
            return Err(Error::arg(
                "front end",
                "--vl",
                format!(
                    "{}: Qwen3-VL {what} = {got}, but the policy's {} = {}",
                    vl_dir.display(),
                    want.0,
                    want.1
                ),
            ));
        }
    }
    Ok(())
}

/// `ewam infer --vl DIR --image FILE --prompt TEXT`: Qwen3-VL and the policy
/// call in one submission; the hidden states stay on the device.
pub fn infer_with_vl(
    choice: &AdapterChoice,
    args: &InferArgs,
    file: &WeightFile,
    call: &CallOptions,
    options: PlanOptions,
) -> Result<()> {
    let (weights, inputs_path) = args.call.files()?;
    let mut inputs_named: Vec<(&str, &Path)> =
        vec![("--weights", weights), ("--inputs", inputs_path)];
    let front = front_inputs(&args.front);
    inputs_named.extend(borrowed(&front));
    check_out("infer", &args.out, args.force, &inputs_named)?;
    if args.cpu {
        return Err(Error::arg(
            "infer",
            "--cpu",
            "not with --vl: run `ewam vl --cpu` and then `ewam infer --cpu`",
        ));
    }
    let (dir, images, prompt) = front_parts("infer", &args.front)?;
    let cfg = file.config().clone();
    let start = std::time::Instant::now();
    let engine = Engine::new(open(choice)?, file, true)?;
    let vl = VlEngine::open(&engine.ctx, dir, true)?;
    check_vl_fits(&cfg, &vl.cfg, dir)?;
    let req = vl.prepare(&images, prompt)?;
    let mask: Vec<u8> = req.prompt.image_mask.iter().map(|&m| u8::from(m)).collect();
    let arrays = read_arrays(inputs_path)?;
    let label = inputs_path.display().to_string();
    let inputs = crate::models::ewam::io::Inputs::from_arrays_front(
        &cfg,
        &arrays,
        args.call.seed,
        &label,
        &[mask],
        false,
    )?;
    if call.rtc.is_some() && inputs.rtc.is_none() {
        return Err(Error::arg(
            "infer",
            "--rtc",
            format!("{label} has no `rtc.prefix`/`rtc.delay`"),
        ));
    }
    let plan = vl.plan(&engine.ctx, &req.shape)?;
    let plan = plan
        .lock()
        .map_err(|_| Error::Internal("VL plan lock poisoned".into()))?;
    plan.upload(&engine.ctx, &vl.cfg, &req)?;
    let front = Front {
        dispatches: plan.dispatches().iter().collect(),
        hidden: vec![plan.hidden()?],
        cond: Vec::new(),
    };
    let (outputs, _) = engine.run_front(&inputs, call, options, &front)?;
    outputs.write(&args.out, &cfg)?;
    eprintln!(
        "wrote {} (Qwen3-VL {} tokens + policy, {} steps, \
         GPU, one submission, {:.2} s)",
        args.out.display(),
        req.prompt.ids.len(),
        outputs.steps,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `ewam infer --bundle DIR --image FILE [--image FILE] --prompt TEXT
/// [--state FILE]`: the bundle's VAE encoder (first image), Qwen3-VL (all
/// images and the prompt) and the policy in one submission
/// ([`crate::pipeline::BundleEngine`]).
pub fn infer_bundle(choice: &AdapterChoice, args: &InferArgs, dir: &Path) -> Result<()> {
    use crate::pipeline::{BundleEngine, BundleOptions, Observation};
    let bundle_files = crate::bundle::input_files(dir);
    let mut inputs_named: Vec<(&str, &Path)> = bundle_files
        .iter()
        .map(|f| ("--bundle", f.as_path()))
        .collect();
    let front = front_inputs(&args.front);
    inputs_named.extend(borrowed(&front));
    if let Some(st) = &args.call.state {
        inputs_named.push(("--state", st.as_path()));
    }
    check_out("infer", &args.out, args.force, &inputs_named)?;
    if args.cpu {
        return Err(Error::arg(
            "infer",
            "--cpu",
            "not with --bundle: the bundle's front end runs on the GPU",
        ));
    }
    let bundle = crate::bundle::Bundle::open(dir)?;
    if let Some(png_dir) = &args.future_png {
        let n = crate::models::wan_vae::engine::out_frames(
            &bundle.vae,
            bundle.config().video.future_frames,
        );
        let names = frame_names(n);
        crate::files::outfile::check(&crate::files::outfile::Output {
            command: "infer",
            flag: "--future-png",
            target: crate::files::outfile::Target::Dir(png_dir, &names),
            force: args.force,
            inputs: &inputs_named,
        })?;
    }
    if args.front.image.is_empty() {
        return Err(Error::arg(
            "infer",
            "--image",
            "required with --bundle: the camera image (the first one is also the VAE's \
             condition frame)",
        ));
    }
    let prompt = args.front.prompt.as_deref().ok_or_else(|| {
        Error::arg(
            "infer",
            "--prompt",
            "required with --bundle: the instruction",
        )
    })?;
    if args.check_weights {
        crate::models::ewam::finite::check(&bundle.policy)?;
    }
    let call = args.call_options(bundle.config())?;
    let (arrays, label) = match &args.call.state {
        Some(st) => (read_arrays(st)?, st.display().to_string()),
        None => (Arrays::new(), "the default state (zeros)".to_string()),
    };
    crate::pipeline::check_arrays(bundle.config(), &arrays, &label)?;
    let images = args
        .front
        .image
        .iter()
        .map(Rgb8::from_file)
        .collect::<Result<Vec<_>>>()?;
    let start = std::time::Instant::now();
    let engine = BundleEngine::new(open(choice)?, bundle, true)?;
    let obs = Observation {
        images: &images,
        prompt,
        arrays: &arrays,
        label: &label,
        seed: args.call.seed,
    };
    let options = BundleOptions {
        plan: PlanOptions {
            check_activations: args.check_activations,
            ..Default::default()
        },
        profile: false,
    };
    let (outputs, timing) = engine.call(&obs, &call, options)?;
    outputs.write(&args.out, engine.config())?;
    if let Some(png_dir) = &args.future_png {
        write_future_pngs(&engine, &outputs, png_dir)?;
    }
    let (h, w) = engine.canvas();
    eprintln!(
        "wrote {} (bundle: VAE {h} x {w} canvas + Qwen3-VL {} image(s) + policy, {} steps, \
         GPU, one submission of {:.1} ms; {:.2} s with loading)",
        args.out.display(),
        images.len(),
        outputs.steps,
        timing.call.gpu_ms,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Decode sample 0's predicted future latent with the bundle's VAE decoder
/// and write its frames into `dir` (the caller checked the names).
fn write_future_pngs(
    engine: &crate::pipeline::BundleEngine,
    outputs: &crate::models::ewam::call::Outputs,
    dir: &Path,
) -> Result<()> {
    let start = std::time::Instant::now();
    let frames = engine.decode_future(outputs)?;
    let written = write_frame_pngs(dir, &frames)?;
    eprintln!(
        "wrote {} predicted future frames {} x {} into {} (VAE decoder on the GPU, {:.2} s)",
        written.len(),
        frames.w,
        frames.h,
        dir.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `ewam vae encode`: the image, resized to the canvas when its size
/// differs (Catmull-Rom), in [-1, 1], through the VAE encoder on the GPU as
/// one causal first frame; writes `video.cond_latent [1, z, 1, H/16, W/16]`.
pub fn vae_encode(choice: &AdapterChoice, a: &VaeEncodeArgs) -> Result<()> {
    use crate::models::wan_vae::{config::WanVaeConfig, engine::VaeEncoder};
    let vae_files = crate::bundle::dir_files(&a.vae);
    let mut inputs: Vec<(&str, &Path)> = vec![("--image", a.image.as_path())];
    if let Some(w) = &a.weights {
        inputs.push(("--weights", w.as_path()));
    }
    inputs.extend(vae_files.iter().map(|f| ("--vae", f.as_path())));
    check_out("vae encode", &a.out, a.force, &inputs)?;
    let img = Rgb8::from_file(&a.image)?;
    let ctx = open(choice)?;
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
    let x = crate::images::canvas_image(&enc.cfg, &img, h, w)?;
    let start = std::time::Instant::now();
    let out = enc.encode(&ctx, &x)?;
    let (z, (lh, lw)) = (enc.cfg.z_dim, WanVaeConfig::latent_hw(&enc.cfg, h, w)?);
    let mut arrays = Arrays::new();
    arrays.insert(
        "video.cond_latent".into(),
        Array::f32(&[1, z, 1, lh, lw], out.cond_latent.data.clone()),
    );
    write_arrays(&a.out, &arrays, &Default::default())?;
    eprintln!(
        "wrote {} (video.cond_latent [1, {z}, 1, {lh}, {lw}] of a {h} x {w} canvas, GPU in {:.2} s)",
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The latent keys `ewam vae decode` reads by default, in order of preference.
pub const DECODE_KEYS: [&str; 2] = ["video.future_latent", "video.cond_latent"];

/// `ewam vae decode`: one sample of a normalised latent `[B, z, T, h, w]`
/// (`--key`, else `video.future_latent`, else `video.cond_latent`) through
/// the VAE decoder on the GPU (diffusers' causal chunking), written as
/// `frame_000.png` ... (`1 + 4 (T - 1)` frames for Wan2.2) into `--out`,
/// and with `--arrays` the f32 frames `video.frames [1, 3, F, H, W]`.
pub fn vae_decode(choice: &AdapterChoice, a: &VaeDecodeArgs) -> Result<()> {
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
    }
    let ctx = open(choice)?;
    let dec = engine::VaeDecoder::open(&ctx, &a.vae)?;
    let n = z * t * h * w;
    let sample = &data[a.sample * n..(a.sample + 1) * n];
    let start = std::time::Instant::now();
    dec.plan(&ctx, h, w)?;
    let plan_secs = start.elapsed().as_secs_f64();
    let start = std::time::Instant::now();
    let frames = dec.decode(&ctx, sample, [z, t, h, w])?;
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

/// The VAE's latent channels must be the policy's `video.latent_channels`.
pub fn check_vae_fits(
    policy: &Config,
    vae: &crate::models::wan_vae::config::WanVaeConfig,
    dir: &Path,
) -> Result<()> {
    if vae.z_dim != policy.video.latent_channels {
        return Err(Error::arg(
            "front end",
            "--vae",
            format!(
                "{}: the VAE's z_dim = {}, but the policy's video.latent_channels = {}",
                dir.display(),
                vae.z_dim,
                policy.video.latent_channels
            ),
        ));
    }
    Ok(())
}
