//! `ewam infer`: one policy call from an inputs file, or (with `--vl`)
//! images and an instruction through Qwen3-VL first, or (with `--bundle`)
//! the VAE encoder, Qwen3-VL and the policy in one submission.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::common::*;
use super::vae::{frame_names, write_frame_pngs};
use super::vl::{borrowed, front_inputs, front_parts, VlFiles};
use crate::bundle::check_vl_fits;
use crate::context::{AdapterChoice, Context};
use crate::files::arrays::{read_arrays, Arrays};
use crate::images::Rgb8;
use crate::models::ewam::call::{CallOptions, Intervention, Outputs};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{Config, Engine, PlanOptions, WeightFile, Weights};
use crate::models::qwen3vl::engine::VlEngine;
use crate::models::qwen3vl::prompt::Tokenizer;
use crate::pipeline::{BundleEngine, BundleOptions, FrontEnd, HiddenCache, Observation, Pipeline};
use crate::{Error, Result};

/// The weights, the observation and the call's length and seed: shared by
/// `infer` and `probe`.
#[derive(clap::Args, Debug, Clone)]
pub struct CallFiles {
    /// Weights file (safetensors with `ewam.config` metadata).
    #[arg(long, value_name = "FILE")]
    pub weights: PathBuf,
    /// Inputs file (SPEC section 6 arrays).
    #[arg(long, value_name = "FILE")]
    pub inputs: PathBuf,
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Seed of the noise the inputs do not carry.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// What `ewam infer` runs: a weights file on an inputs file, or a bundle
/// on camera images, an instruction and an optional state file; and the
/// call's length and seed.
#[derive(clap::Args, Debug, Clone)]
pub struct InferFiles {
    /// Weights file (safetensors with `ewam.config` metadata); required
    /// unless --bundle.
    #[arg(long, value_name = "FILE", required_unless_present = "bundle")]
    pub weights: Option<PathBuf>,
    /// Inputs file (SPEC section 6 arrays); required unless --bundle.
    #[arg(long, value_name = "FILE", required_unless_present = "bundle")]
    pub inputs: Option<PathBuf>,
    /// A bundle directory (SPEC section 11: ewam.safetensors, vl/, vae/):
    /// the first --image, resized to the policy's canvas, through the VAE
    /// encoder into the condition latent; every --image and --prompt
    /// through Qwen3-VL; then the policy, all in one submission.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "inputs", "vl"])]
    pub bundle: Option<PathBuf>,
    /// With --bundle: an arrays file with `action.state [1, state_dim]` and
    /// optionally `video.noise`, `action.noise`, `rtc.prefix`/`rtc.delay`
    /// (never `vl.*` or `video.cond_latent`: the bundle computes them).
    /// Default: zero state, noise from --seed.
    #[arg(long, value_name = "FILE", requires = "bundle")]
    pub state: Option<PathBuf>,
    /// Flow steps.
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Seed of the noise the inputs do not carry.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl InferFiles {
    /// `--weights` and `--inputs` (clap requires them without --bundle).
    pub fn files(&self) -> Result<(&std::path::Path, &std::path::Path)> {
        fn need<'a>(v: &'a Option<PathBuf>, flag: &str, what: &str) -> Result<&'a std::path::Path> {
            v.as_deref().ok_or_else(|| {
                Error::arg("infer", flag, format!("required unless --bundle: {what}"))
            })
        }
        Ok((
            need(&self.weights, "--weights", "the weights file")?,
            need(&self.inputs, "--inputs", "the inputs file")?,
        ))
    }
}

/// Arguments of `ewam infer`.
#[derive(clap::Args, Debug, Clone)]
pub struct InferArgs {
    #[command(flatten)]
    pub call: InferFiles,
    /// Compute the VL hidden states in the engine (Qwen3-VL), in the same
    /// submission as the policy call; the inputs file then holds no `vl.*`
    /// (--vl), or the bundle's Qwen3-VL reads --image and --prompt.
    #[command(flatten)]
    pub front: VlFiles,
    /// Outputs file; written only when the call succeeds.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out (never a device, FIFO,
    /// socket, directory or symbolic link, nor an input file), and existing
    /// frames in --future-png.
    #[arg(long)]
    pub force: bool,
    /// With --bundle: also decode the predicted future latent with the
    /// bundle's VAE decoder and write its frames as `frame_NNN.png` into DIR
    /// (created if missing).
    #[arg(long, value_name = "DIR")]
    pub future_png: Option<PathBuf>,
    /// Run the plain CPU reference instead of the GPU.
    #[arg(long)]
    pub cpu: bool,
    /// Also write `attention.allocation [B, steps, layers, 5]`.
    #[arg(long)]
    pub attention_allocation: bool,
    /// Hide sources from action queries in a block range, e.g. `future@10-19`
    /// (sources: vl, vl_text, vl_image, condition, future, video, action;
    /// several joined by commas; repeatable).
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub intervene: Vec<String>,
    #[command(flatten)]
    pub rtc: RtcArgs,
    /// Scan the weights for NaN/Inf at load (as `ewam check-weights`).
    #[arg(long)]
    pub check_weights: bool,
    /// Also check the residual streams after every block of every step, so
    /// that a non-finite result names the first (step, block, stream) that
    /// went non-finite (also `EWAM_CHECK_ACTIVATIONS=1`; GPU only).
    #[arg(long)]
    pub check_activations: bool,
}

impl InferArgs {
    /// The call options these arguments ask of a model with config `cfg`.
    pub fn call_options(&self, cfg: &Config) -> Result<CallOptions> {
        call_options(
            cfg,
            self.call.steps,
            self.attention_allocation,
            &self.intervene,
            &self.rtc,
        )
    }
}

/// The call options of `ewam infer`'s flags (`--steps`,
/// `--attention-allocation`, `--intervene`, `--rtc*`), checked against a
/// model with config `cfg` (also `import ewam`'s `infer`).
pub fn call_options(
    cfg: &Config,
    steps: usize,
    attention_allocation: bool,
    intervene: &[String],
    rtc: &RtcArgs,
) -> Result<CallOptions> {
    let rtc = rtc.options("infer")?;
    let interventions = intervene
        .iter()
        .map(|s| Intervention::parse(s, cfg.layers))
        .collect::<Result<Vec<_>>>()?;
    let call = CallOptions {
        steps,
        telemetry: attention_allocation,
        interventions,
        rtc,
        ..Default::default()
    };
    call.validate(cfg)?;
    Ok(call)
}

/// `ewam infer`: check everything, run, and only then write `--out`.
pub fn run(choice: &AdapterChoice, args: &InferArgs) -> Result<()> {
    if let Some(dir) = &args.call.bundle {
        return infer_bundle(choice, args, dir);
    }
    if args.call.state.is_some() {
        // clap's `requires` does not fire while --weights (which conflicts
        // with --bundle) is given.
        return Err(Error::arg(
            "infer",
            "--state",
            "only with --bundle (without it, the state is in the --inputs file)",
        ));
    }
    if args.future_png.is_some() {
        return Err(Error::arg(
            "infer",
            "--future-png",
            "only with --bundle (its VAE decodes the predicted future; without a bundle, \
             run `ewam vae decode` on the outputs file)",
        ));
    }
    let (weights, inputs_path) = args.call.files()?;
    check_out(
        "infer",
        "--out",
        &args.out,
        args.force,
        &[("--weights", weights), ("--inputs", inputs_path)],
    )?;
    let file = WeightFile::open(weights)?;
    if args.check_weights {
        crate::files::finite::check(&file)?;
    }
    let cfg = file.config().clone();
    let call = args.call_options(&cfg)?;
    if args.front.vl.is_some() {
        return infer_with_vl(choice, args, &file, &call);
    }
    super::vl::no_front_flags("infer", &args.front)?;
    let inputs = Inputs::read(inputs_path, &cfg, args.call.seed)?;
    if call.rtc.is_some() && inputs.rtc.is_none() {
        return Err(Error::arg(
            "infer",
            "--rtc",
            format!("{} has no `rtc.prefix`/`rtc.delay`", inputs_path.display()),
        ));
    }
    let start = std::time::Instant::now();
    let outputs = if args.cpu {
        infer_cpu(&file, &inputs, &call)?
    } else {
        let options = crate::PlanOptions {
            check_activations: args.check_activations,
            ..Default::default()
        };
        infer_gpu(choice, &file, &inputs, &call, options)?
    };
    outputs.write(&args.out, &cfg)?;
    eprintln!(
        "wrote {} (batch {}, {} steps, {} in {:.2} s)",
        args.out.display(),
        outputs.batch,
        outputs.steps,
        if args.cpu { "CPU reference" } else { "GPU" },
        start.elapsed().as_secs_f64()
    );
    Ok(())
}

/// One call on the CPU reference (weights dequantised to f32 in memory).
pub fn infer_cpu(file: &WeightFile, inputs: &Inputs, call: &CallOptions) -> Result<Outputs> {
    let weights = Weights::from_file(file)?;
    crate::models::ewam::reference::policy_call(&weights, inputs, call)
}

/// One call on the GPU.
pub fn infer_gpu(
    choice: &AdapterChoice,
    file: &WeightFile,
    inputs: &Inputs,
    call: &CallOptions,
    options: crate::PlanOptions,
) -> Result<Outputs> {
    let ctx = Context::with_choice(choice)?;
    let engine = crate::models::ewam::Engine::new(ctx, file, true)?;
    engine.run_with(inputs, call, options).map(|(o, _)| o)
}

/// Print each sample's decoded subtask (models with a decoder; special
/// tokens skipped) as `subtask[b]: TEXT` on stdout.
fn print_subtask(out: &Outputs, tok: &Tokenizer) -> Result<()> {
    let Some(s) = &out.subtask else {
        return Ok(());
    };
    for b in 0..s.length.len() {
        let ids: Vec<u32> = s.ids(b).iter().map(|&t| t as u32).collect();
        println!("subtask[{b}]: {:?} ({} ids)", tok.decode(&ids)?, ids.len());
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
) -> Result<()> {
    let (weights, inputs_path) = args.call.files()?;
    let mut inputs_named: Vec<(&str, &Path)> =
        vec![("--weights", weights), ("--inputs", inputs_path)];
    let front = front_inputs(&args.front);
    inputs_named.extend(borrowed(&front));
    check_out("infer", "--out", &args.out, args.force, &inputs_named)?;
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
    let mut engine = Engine::new(Context::with_choice(choice)?, file, true)?;
    let vl = VlEngine::open(&engine.ctx, dir, true)?;
    check_vl_fits(&cfg, &vl.cfg, dir)?;
    engine.attach_vl(&vl)?;
    let vl = Arc::new(vl);
    let front = FrontEnd::new(vl.clone(), None, 1, HiddenCache::disabled());
    let pipeline = Pipeline::new(engine, front);
    let arrays = read_arrays(inputs_path)?;
    let label = inputs_path.display().to_string();
    let (outputs, timing) =
        call_pipeline(&pipeline, args, call, &images, prompt, (&arrays, &label))?;
    outputs.write(&args.out, &cfg)?;
    print_subtask(&outputs, &vl.tokenizer)?;
    eprintln!(
        "wrote {} (Qwen3-VL {} tokens + policy, {} steps, \
         GPU, one submission, {:.2} s)",
        args.out.display(),
        timing.vl_tokens,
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
    check_out("infer", "--out", &args.out, args.force, &inputs_named)?;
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
        crate::files::outfile::check_apart(
            "infer",
            &[
                ("--out", crate::files::outfile::Target::File(&args.out)),
                (
                    "--future-png",
                    crate::files::outfile::Target::Dir(png_dir, &names),
                ),
            ],
        )?;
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
        bundle.check_weights()?;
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
    super::vl::check_image_sizes(&bundle.vl_dir, &args.front.image, &images)?;
    let start = std::time::Instant::now();
    let engine = BundleEngine::new(Context::with_choice(choice)?, bundle, true)?;
    let (outputs, timing) = call_pipeline(
        &engine.pipeline,
        args,
        &call,
        &images,
        prompt,
        (&arrays, &label),
    )?;
    outputs.write(&args.out, engine.config())?;
    print_subtask(&outputs, &engine.front().vl.tokenizer)?;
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

/// One call of `pipeline` on the command's images, instruction and
/// `(arrays, label)` (the inputs file or the state).
fn call_pipeline(
    pipeline: &Pipeline,
    args: &InferArgs,
    call: &CallOptions,
    images: &[Rgb8],
    prompt: &str,
    (arrays, label): (&Arrays, &str),
) -> Result<(Outputs, crate::pipeline::BundleTiming)> {
    let obs = Observation {
        images,
        prompt,
        arrays,
        label,
        seed: args.call.seed,
    };
    let options = BundleOptions {
        plan: PlanOptions {
            check_activations: args.check_activations,
            ..Default::default()
        },
        profile: false,
    };
    pipeline.call(&obs, call, options)
}

/// Decode sample 0's predicted future latent with the bundle's VAE decoder
/// and write its frames into `dir` (the caller checked the names).
fn write_future_pngs(
    engine: &BundleEngine,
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
