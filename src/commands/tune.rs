//! `ewam tune`: measure the fastest correct kernel of every shape class a plan uses.

use std::path::PathBuf;

use ewam_kernels::Gpu;

use super::common::*;
use crate::context::{AdapterChoice, Context};
use crate::models::ewam::{Config, Engine, WeightFile};
use crate::tune::TuneMode;
use crate::{Error, Result};

/// Arguments of `ewam tune`.
#[derive(clap::Args, Debug, Clone)]
pub struct TuneArgs {
    /// small, paper or tiny (random weights, cached like the demo's).
    #[arg(long, default_value = "small", conflicts_with = "weights")]
    pub preset: String,
    /// Tune for this weights file instead of a preset.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Batch sizes, comma-separated.
    #[arg(long, default_value = "1", value_delimiter = ',')]
    pub batch: Vec<usize>,
    /// VL tokens per sample.
    #[arg(long, default_value_t = 192)]
    pub vl_tokens: usize,
    /// Weight dtype of the preset (default: bf16 for paper, f32 otherwise).
    #[arg(long)]
    pub dtype: Option<String>,
    /// Five timed runs per candidate instead of two.
    #[arg(long)]
    pub full: bool,
    /// Where preset weights are cached (as for the demo).
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
}

/// The batch sizes and VL rows `ewam tune` is asked for: each >= 1 (checked
/// before any file is opened).
pub fn check_tune_counts(batches: &[usize], vl_tokens: usize) -> Result<()> {
    if batches.is_empty() || batches.contains(&0) || vl_tokens == 0 {
        return Err(Error::arg(
            "tune",
            "--batch/--vl-tokens",
            "every value must be >= 1",
        ));
    }
    Ok(())
}

/// Check the sizes `ewam tune` builds plans for against the model `cfg`
/// (named errors before the weights load); returns the text rows of those
/// plans (16 with cross-attention, else 0).
pub fn check_tune_sizes(cfg: &Config, batches: &[usize], vl_tokens: usize) -> Result<usize> {
    let text_len = if cfg.video.cross_attn { 16 } else { 0 };
    check_sizes(cfg, "tune", batches, vl_tokens, text_len, &[1])?;
    Ok(text_len)
}

/// Build (not keep) the plans of `batches` at `vl_tokens` VL rows and
/// `text_len` text rows ([`check_tune_sizes`]): every GEMM and attention
/// launch consults the tuner for its shape class (also `import ewam`'s
/// `tune`).
pub fn build_plans(
    engine: &Engine,
    batches: &[usize],
    vl_tokens: usize,
    text_len: usize,
) -> Result<()> {
    for &batch in batches {
        let shape = crate::PlanShape {
            batch,
            vl_tokens,
            text_len,
            max_steps: crate::DEFAULT_MAX_STEPS,
        };
        engine.build_plan(shape, Default::default())?;
    }
    Ok(())
}

/// `ewam tune`: build the plans of `batches` (each GEMM launch measures its
/// shape class on first use), then print the tuner's table.
pub fn run(choice: &AdapterChoice, a: &TuneArgs) -> Result<()> {
    let path = preset_weights(
        "tune",
        &a.preset,
        a.weights.clone(),
        a.dtype.clone(),
        a.cache.clone(),
    )?;
    let mode = if a.full {
        TuneMode::Full
    } else {
        TuneMode::Quick
    };
    let choice = &AdapterChoice {
        tune: Some(mode),
        ..choice.clone()
    };
    let (weights, batches, vl_tokens) = (path.as_path(), a.batch.as_slice(), a.vl_tokens);
    check_tune_counts(batches, vl_tokens)?;
    let file = WeightFile::open(weights)?;
    let text_len = check_tune_sizes(file.config(), batches, vl_tokens)?;
    let ctx = Context::with_choice(choice)?;
    println!(
        "adapter: {} (precision {})",
        ctx.describe(),
        ctx.precision()
    );
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    build_plans(&engine, batches, vl_tokens, text_len)?;
    let tuner = engine
        .ctx
        .tuner()
        .ok_or_else(|| Error::Internal("the context has no tuner".into()))?;
    print!("{}", tuner.report());
    println!(
        "{} shape classes measured now, {} in the cache",
        tuner.measured().len(),
        tuner.entries().len()
    );
    Ok(())
}
