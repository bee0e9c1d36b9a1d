//! `ewam init-weights` (a preset's random policy weights, Qwen3-VL
//! checkpoint, Wan2.2 VAE or whole bundle) and `ewam init-inputs` (a
//! synthetic observation for a weights file's model).

use std::path::PathBuf;

use ewam_kernels::Dtype;

use super::common::*;
use crate::models::ewam::io::Inputs;
use crate::models::ewam::{AttentionMask, Config, WeightFile};
use crate::{Error, Result};

/// Arguments of `ewam init-weights`.
#[derive(clap::Args, Debug, Clone)]
pub struct InitWeightsArgs {
    /// tiny, small or paper.
    #[arg(long)]
    pub preset: String,
    #[arg(long)]
    pub seed: u64,
    /// Storage dtype of every tensor: f32, f16 or bf16.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// The policy's joint-attention mask: asymmetric (SPEC section 4) or
    /// bidirectional (the paper's ablation, SPEC section 8: every stream
    /// sees every stream). The weights are the same tensors either way.
    #[arg(long, default_value = "asymmetric", value_parser = ["asymmetric", "bidirectional"])]
    pub attention_mask: String,
    /// Add a random subtask decoder (SPEC section 12; the paper preset gets
    /// its sizes). With `--out`, the tiny and small presets' file also holds
    /// its embedding (the demo tokenizer's 512 rows); a bundle's and the
    /// paper preset's decoder reads the Qwen3-VL checkpoint's.
    #[arg(long)]
    pub subtask: bool,
    /// The policy's weights file.
    #[arg(long, value_name = "FILE", required_unless_present_any = ["vl_out", "vae_out", "bundle_out"])]
    pub out: Option<PathBuf>,
    /// Also (or only) write a random Qwen3-VL checkpoint directory whose
    /// width and layers fit the preset's VL stream (with a small
    /// tokenizer), for `ewam vl` / `infer --vl`.
    #[arg(long, value_name = "DIR")]
    pub vl_out: Option<PathBuf>,
    /// Also (or only) write a random Wan2.2 VAE directory (diffusers
    /// `AutoencoderKLWan`) whose `z_dim` is the preset's latent channels,
    /// for `ewam vae encode`.
    #[arg(long, value_name = "DIR")]
    pub vae_out: Option<PathBuf>,
    /// Write a random bundle instead (SPEC section 11: ewam.safetensors,
    /// vl/, vae/ in DIR, parts that fit each other), for `infer --bundle`,
    /// `serve --bundle` and the demo.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["out", "vl_out", "vae_out"])]
    pub bundle_out: Option<PathBuf>,
    /// Replace existing regular files at --out (never a device, FIFO,
    /// socket, directory or symbolic link, nor an input file) and the
    /// checkpoint's files in --vl-out.
    #[arg(long)]
    pub force: bool,
}

/// Arguments of `ewam init-inputs`.
#[derive(clap::Args, Debug, Clone)]
pub struct InitInputsArgs {
    /// The model the observation is for.
    #[arg(long, value_name = "FILE")]
    pub weights: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// VL tokens per sample (the longest sample).
    #[arg(long, default_value_t = 192)]
    pub vl_tokens: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Replace an existing regular file at --out (never a device, FIFO,
    /// socket, directory or symbolic link, nor an input file).
    #[arg(long)]
    pub force: bool,
}

/// `ewam init-inputs`.
pub fn init_inputs(a: &InitInputsArgs) -> Result<()> {
    let (weights, out) = (a.weights.as_path(), a.out.as_path());
    let (batch, vl_tokens, seed, force) = (a.batch, a.vl_tokens, a.seed, a.force);
    check_out(
        "init-inputs",
        "--out",
        out,
        force,
        &[("--weights", weights)],
    )?;
    let cfg = WeightFile::open(weights)?.config().clone();
    if batch == 0 || vl_tokens == 0 {
        return Err(Error::arg(
            "init-inputs",
            "--batch/--vl-tokens",
            "must be >= 1",
        ));
    }
    Inputs::try_synthetic(&cfg, "init-inputs", batch, vl_tokens, seed)?.write(out, &cfg)?;
    eprintln!(
        "wrote {} (batch {batch}, {vl_tokens} VL tokens, seed {seed})",
        out.display()
    );
    Ok(())
}

/// What `ewam init-weights` writes.
struct InitOuts<'a> {
    policy: Option<&'a std::path::Path>,
    vl: Option<&'a std::path::Path>,
    vae: Option<&'a std::path::Path>,
}

/// `init-weights --dtype`.
fn init_dtype(dtype: &str) -> Result<Dtype> {
    Dtype::parse_weight(dtype).map_err(|_| {
        Error::arg(
            "init-weights",
            "--dtype",
            format!("`{dtype}`: expected f32, f16 or bf16"),
        )
    })
}

/// `init-weights --bundle-out DIR`.
fn init_bundle(
    preset: &str,
    variant: (AttentionMask, bool),
    seed: u64,
    dtype: &str,
    dir: &std::path::Path,
    force: bool,
) -> Result<()> {
    let dtype = init_dtype(dtype)?;
    if !crate::models::ewam::config::PRESETS.contains(&preset) {
        return Err(Error::arg(
            "init-weights",
            "--preset",
            format!(
                "`{preset}`: expected one of {}",
                crate::models::ewam::config::PRESETS.join(", ")
            ),
        ));
    }
    let names = crate::bundle::files();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    check_dir_out("--bundle-out", dir, &names, force)?;
    let [p, v, a] = crate::bundle::write_random_with(preset, variant, seed, dtype, dir)?;
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    eprintln!(
        "wrote bundle {} (`{preset}`, seed {seed}, {dtype}: policy {:.1} MiB, Qwen3-VL {:.1} MiB, \
         Wan2.2 VAE {:.1} MiB of tensors)",
        dir.display(),
        mib(p),
        mib(v),
        mib(a)
    );
    Ok(())
}

/// `ewam init-weights`.
pub fn init_weights(a: &InitWeightsArgs) -> Result<()> {
    let (preset, seed, dtype, force) = (a.preset.as_str(), a.seed, a.dtype.as_str(), a.force);
    let mask = AttentionMask::parse(&a.attention_mask).ok_or_else(|| {
        Error::arg(
            "init-weights",
            "--attention-mask",
            format!(
                "`{}`: expected one of {}",
                a.attention_mask,
                AttentionMask::NAMES.join(", ")
            ),
        )
    })?;
    if let Some(dir) = &a.bundle_out {
        return init_bundle(preset, (mask, a.subtask), seed, dtype, dir, force);
    }
    let outs = InitOuts {
        policy: a.out.as_deref(),
        vl: a.vl_out.as_deref(),
        vae: a.vae_out.as_deref(),
    };
    let (out, vl_out) = (outs.policy, outs.vl);
    let mut cfg = Config::preset(preset).map_err(|_| {
        Error::arg(
            "init-weights",
            "--preset",
            format!(
                "`{preset}`: expected one of {}",
                crate::models::ewam::config::PRESETS.join(", ")
            ),
        )
    })?;
    cfg.attention_mask = mask;
    // The decoder's own embedding: the demo vocabulary's rows (tiny, small);
    // the paper preset's decoder reads Qwen3-VL's 151,936-row head.
    let embed_vocab =
        (a.subtask && preset != "paper").then_some(crate::models::qwen3vl::config::DEMO_VOCAB);
    if a.subtask {
        cfg.subtask = Some(crate::models::ewam::SubtaskConfig::preset(
            preset, cfg.vl.dim,
        ));
    }
    let dtype = init_dtype(dtype)?;
    if let Some(out) = out {
        check_out("init-weights", "--out", out, force, &[])?;
    }
    let vl_cfg = crate::models::qwen3vl::config::Qwen3VlConfig::preset(preset)?;
    if let Some(dir) = vl_out {
        crate::bundle::check_vl_fits(&cfg, &vl_cfg, dir)?;
        check_dir_out("--vl-out", dir, &crate::models::qwen3vl::init::FILES, force)?;
    }
    let vae_cfg = crate::models::wan_vae::config::WanVaeConfig::preset(preset)?;
    if let Some(dir) = outs.vae {
        crate::bundle::check_vae_fits(&cfg, &vae_cfg, dir)?;
        check_dir_out(
            "--vae-out",
            dir,
            &crate::models::wan_vae::init::FILES,
            force,
        )?;
    }
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    if let Some(out) = out {
        let bytes = crate::models::ewam::checkpoint::init_weights_with(
            &cfg,
            embed_vocab,
            seed,
            dtype,
            out,
            true,
        )?;
        let decoder = match (&cfg.subtask, embed_vocab) {
            (None, _) => "",
            (Some(_), Some(_)) => ", a subtask decoder with its embedding",
            (Some(_), None) => {
                ", a subtask decoder reading the Qwen3-VL checkpoint's embedding (--vl, --bundle)"
            }
        };
        eprintln!(
            "wrote {} ({preset}, {} mask{decoder}, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            out.display(),
            mask.name(),
            mib(bytes)
        );
    }
    if let Some(dir) = vl_out {
        let bytes =
            crate::models::qwen3vl::init::write_checkpoint(&vl_cfg, seed, dtype, dir, true)?;
        eprintln!(
            "wrote {} (Qwen3-VL `{preset}`, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            dir.display(),
            mib(bytes)
        );
    }
    if let Some(dir) = outs.vae {
        let bytes = crate::models::wan_vae::init::write_vae(&vae_cfg, seed, dtype, dir, true)?;
        eprintln!(
            "wrote {} (Wan2.2 VAE `{preset}`, seed {seed}, {dtype}, {:.1} MiB of tensors)",
            dir.display(),
            mib(bytes)
        );
    }
    Ok(())
}
