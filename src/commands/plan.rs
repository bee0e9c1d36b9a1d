//! `ewam plan`: the plan's dispatch list as the engine would build it on an
//! adapter (a simulated profile, or the adapter at hand), with the
//! heuristics' kernel choices and no measurement, reported per GEMM shape
//! class ([`PlanReport`]). Needs no GPU with `--adapter-profile` (wgpu's
//! noop backend validates every launch) and no weights (placeholders of the
//! config's shapes).

use std::path::PathBuf;

use ewam_kernels::profiles;
use ewam_kernels::{Dtype, Error, Result};

use crate::context::{AdapterChoice, Context};
use crate::models::ewam::{Config, DeviceWeights, WeightFile};
use crate::models::ewam::{Plan, PlanOptions, PlanReport, PlanShape};

/// Arguments of `ewam plan`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlanArgs {
    /// tiny, small or paper.
    #[arg(long, default_value = "paper", conflicts_with = "weights")]
    pub preset: String,
    /// The model of this weights file (its header only; no tensor is read).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// A simulated adapter: nvidia, amd, apple, intel or lavapipe
    /// (kernels/profiles.rs); without it, the adapter the engine would use.
    #[arg(long, value_name = "NAME")]
    pub adapter_profile: Option<String>,
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// VL tokens per sample.
    #[arg(long, default_value_t = 192)]
    pub vl_tokens: usize,
    /// Most flow steps a call may ask for (sizes the per-step tables).
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// Storage dtype the weights are assumed to have at the f32 precision
    /// (f32, f16, bf16; default: the weights file's, else bf16 for paper and
    /// f32 for the other presets); the f16 precision holds them as f16.
    #[arg(long)]
    pub dtype: Option<String>,
    /// Plan the model under this joint-attention mask instead of its own
    /// (asymmetric or bidirectional, SPEC section 8).
    #[arg(long, value_parser = ["asymmetric", "bidirectional"])]
    pub attention_mask: Option<String>,
    /// Write the report as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Replace an existing regular file at --json.
    #[arg(long)]
    pub force: bool,
}

/// `ewam plan`.
pub fn run(choice: &AdapterChoice, a: &PlanArgs) -> Result<()> {
    if a.batch == 0 || a.vl_tokens == 0 || a.steps == 0 {
        return Err(Error::arg(
            "plan",
            "--batch/--vl-tokens/--steps",
            "every value must be >= 1",
        ));
    }
    if let Some(j) = &a.json {
        let inputs: Vec<(&str, &std::path::Path)> = a
            .weights
            .iter()
            .map(|w| ("--weights", w.as_path()))
            .collect();
        crate::files::outfile::check(&crate::files::outfile::Output {
            command: "plan",
            flag: "--json",
            target: crate::files::outfile::Target::File(j),
            force: a.force,
            inputs: &inputs,
        })?;
    }
    // The model and its stored dtype: a weights file's (header only), or the
    // preset's (bf16 for paper, as its checkpoints are; f32 otherwise).
    let (cfg, file_dtype) = match &a.weights {
        Some(w) => {
            let f = WeightFile::open(w)?;
            let dt = f.tensors().iter().map(|t| t.dtype).max_by_key(|d| d.size());
            (f.config().clone(), dt)
        }
        None => (Config::preset(&a.preset)?, None),
    };
    let mut cfg = cfg;
    if let Some(m) = &a.attention_mask {
        cfg.attention_mask = crate::models::ewam::AttentionMask::parse(m).ok_or_else(|| {
            Error::arg(
                "plan",
                "--attention-mask",
                format!("`{m}`: expected asymmetric or bidirectional"),
            )
        })?;
    }
    let profile = match &a.adapter_profile {
        Some(name) => Some(profiles::profile(name).ok_or_else(|| {
            Error::arg(
                "plan",
                "--adapter-profile",
                format!(
                    "unknown profile {name:?}; known: {}",
                    profiles::NAMES.join(", ")
                ),
            )
        })?),
        None => None,
    };
    let ctx = match &profile {
        Some(p) => Context::for_profile(p, choice.precision)?,
        None => Context::with_choice(choice)?,
    };
    let stored = match (a.dtype.as_deref(), file_dtype) {
        (Some(d), _) => Dtype::parse_weight(d)?,
        (None, Some(d)) => d,
        (None, None) if a.preset == "paper" => Dtype::BF16,
        (None, None) => Dtype::F32,
    };
    let text_len = if cfg.video.cross_attn {
        crate::models::ewam::io::SYNTHETIC_TEXT_LEN
    } else {
        0
    };
    let weights = DeviceWeights::placeholder(&ctx, &cfg, stored)?;
    let shape = PlanShape {
        batch: a.batch,
        vl_tokens: a.vl_tokens,
        text_len,
        max_steps: a.steps,
    };
    let plan = Plan::new(&ctx, &weights, shape, PlanOptions::default())?;
    let report = PlanReport::of(&plan, &ctx, profile.as_ref());
    print!("{}", report.render());
    if let Some(j) = &a.json {
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| Error::Internal(e.to_string()))?;
        crate::files::stfile::write_atomic(j, text.as_bytes())?;
        eprintln!("wrote {}", j.display());
    }
    Ok(())
}
