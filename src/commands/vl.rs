//! `ewam vl`: Qwen3-VL on images and an instruction, writing the hidden
//! states a policy call reads; the `--vl` flags `infer` shares.

use std::path::{Path, PathBuf};

use super::common::*;
use crate::context::{AdapterChoice, Context};
use crate::files::arrays::{write_arrays, Array, Arrays};
use crate::images::Rgb8;
use crate::models::qwen3vl::config::Qwen3VlConfig;
use crate::models::qwen3vl::engine::{check_generate, VlEngine, VlOutput};
use crate::models::qwen3vl::prompt::Tokenizer;
use crate::{Error, Result};

/// The front end of a call: a Qwen3-VL checkpoint, images and an instruction.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct VlFiles {
    /// Qwen3-VL checkpoint directory (config.json, model.safetensors or
    /// shards, tokenizer.json, preprocessor_config.json).
    #[arg(long, value_name = "DIR")]
    pub vl: Option<PathBuf>,
    /// Camera image (PNG or JPEG), in prompt order; repeatable (with
    /// `infer --bundle`, the first is also the VAE's condition frame).
    #[arg(long, value_name = "FILE")]
    pub image: Vec<PathBuf>,
    /// The instruction.
    #[arg(long, value_name = "TEXT")]
    pub prompt: Option<String>,
}

/// Arguments of `ewam vl`.
#[derive(clap::Args, Debug, Clone)]
pub struct VlArgs {
    #[command(flatten)]
    pub front: VlFiles,
    /// Outputs file (safetensors); written only when the call succeeds.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out.
    #[arg(long)]
    pub force: bool,
    /// Run the plain CPU reference instead of the GPU.
    #[arg(long)]
    pub cpu: bool,
    /// Also continue the prompt greedily by up to N tokens (SPEC section
    /// 12: stops before an id of the checkpoint's `eos_token_id`), in the
    /// same submission: writes `vl.generated [1, n]` i32 (the new ids) and
    /// prints their text.
    #[arg(long, value_name = "N")]
    pub generate: Option<usize>,
}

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
pub(super) fn front_parts<'a>(
    command: &str,
    f: &'a VlFiles,
) -> Result<(&'a Path, Vec<Rgb8>, &'a str)> {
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
    check_image_sizes(dir, &f.image, &images)?;
    Ok((dir, images, prompt))
}

/// Each image's size against the checkpoint `vl_dir`'s resize rule (its
/// aspect ratio, its sides without resizing), errors naming the image file;
/// a preprocessor config that does not load is left to the model's loader.
pub(super) fn check_image_sizes(vl_dir: &Path, paths: &[PathBuf], images: &[Rgb8]) -> Result<()> {
    let pre = vl_dir.join("preprocessor_config.json");
    let Ok(cfg) = crate::models::qwen3vl::image::ImageProcessorConfig::from_file(pre) else {
        return Ok(());
    };
    for (path, img) in paths.iter().zip(images) {
        cfg.resized_size(img.height, img.width)
            .map_err(|e| Error::File {
                path: path.clone(),
                message: e.to_string(),
            })?;
    }
    Ok(())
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

/// The files a front end reads (the images and the `--vl` checkpoint's
/// files), which its outputs must never overwrite.
pub(super) fn front_inputs(f: &VlFiles) -> Vec<(&'static str, PathBuf)> {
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

pub(super) fn borrowed<'a>(v: &'a [(&'static str, PathBuf)]) -> Vec<(&'static str, &'a Path)> {
    v.iter().map(|(k, p)| (*k, p.as_path())).collect()
}

/// `ewam vl`.
pub fn run(choice: &AdapterChoice, args: &VlArgs) -> Result<()> {
    let front = front_inputs(&args.front);
    check_out("vl", "--out", &args.out, args.force, &borrowed(&front))?;
    let (dir, images, prompt) = front_parts("vl", &args.front)?;
    let start = std::time::Instant::now();
    // Before any model is loaded.
    if let Some(n) = args.generate {
        check_generate(n)?;
    }
    let (cfg, out, generated, tok) = if args.cpu {
        run_cpu(dir, &images, prompt, args.generate)?
    } else {
        let ctx = Context::with_choice(choice)?;
        let engine = VlEngine::open(&ctx, dir, true)?;
        let req = engine.prepare(&images, prompt)?;
        let (out, generated) = run_gpu(&ctx, &engine, &req, args.generate)?;
        (engine.cfg.clone(), out, generated, engine.tokenizer)
    };
    crate::math::check_finite("ewam vl", "vl.hidden", &out.hidden)?;
    let arrays = vl_arrays_generated(&cfg, &out, generated.as_deref());
    if let Some(g) = &generated {
        println!("{}", tok.decode(g)?);
    }
    write_arrays(&args.out, &arrays, &Default::default())?;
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

/// One Qwen3-VL call on the GPU, with greedy generation of up to
/// `generate` tokens in the same submission (also `import ewam`'s `vl`).
pub fn run_gpu(
    ctx: &Context,
    engine: &VlEngine,
    req: &crate::models::qwen3vl::engine::VlRequest,
    generate: Option<usize>,
) -> Result<(VlOutput, Option<Vec<u32>>)> {
    Ok(match generate {
        Some(n) => {
            let (o, g) = engine.generate(ctx, req, n)?;
            (o, Some(g))
        }
        None => (engine.run(ctx, req)?, None),
    })
}

/// [`vl_arrays`] and, after a generation, `vl.generated [1, n]` i32.
pub fn vl_arrays_generated(
    cfg: &Qwen3VlConfig,
    out: &VlOutput,
    generated: Option<&[u32]>,
) -> Arrays {
    let mut arrays = vl_arrays(cfg, out);
    if let Some(g) = generated {
        arrays.insert(
            "vl.generated".into(),
            Array::i32(&[1, g.len()], g.iter().map(|&t| t as i32).collect()),
        );
    }
    arrays
}

/// What the CPU reference of `ewam vl` gives: the config, the outputs, the
/// generated ids (with `--generate`) and the tokenizer.
type CpuRun = (Qwen3VlConfig, VlOutput, Option<Vec<u32>>, Tokenizer);

/// The CPU reference on a checkpoint directory: same preprocessing and
/// prompt as the GPU path, and greedy generation of up to `generate` tokens.
pub fn run_cpu(
    dir: &Path,
    images: &[Rgb8],
    prompt: &str,
    generate: Option<usize>,
) -> Result<CpuRun> {
    use crate::models::qwen3vl::{dir::VlDir, image, reference, weights};
    let VlDir {
        cfg,
        image: icfg,
        tokenizer: tok,
        eos,
    } = VlDir::open(dir)?;
    let ck = weights::Checkpoint::open_with(dir, cfg.clone())?;
    let w = weights::load_host(&ck)?;
    let (pixels, grids) = image::preprocess_all(images, &icfg)?;
    let counts: Vec<usize> = grids
        .iter()
        .map(|&g| image::merged_tokens(g, cfg.vision.spatial_merge_size))
        .collect();
    let p = tok.prompt(prompt, &counts)?;
    let out = reference::forward(&w, &cfg, &p.ids, &pixels, &grids)?;
    let generated = match generate {
        Some(n) => Some(reference::generate(&w, &cfg, (&p.ids, &pixels, &grids), n, &eos)?.0),
        None => None,
    };
    let vl = VlOutput {
        hidden: out.hidden.concat(),
        tokens: p.ids.clone(),
        image_mask: p.image_mask.iter().map(|&m| u8::from(m)).collect(),
    };
    Ok((cfg, vl, generated, tok))
}
