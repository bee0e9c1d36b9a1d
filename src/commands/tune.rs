//! `ewam tune`: measure the fastest correct kernel of every shape class a plan uses.

use std::path::PathBuf;

use ewam_kernels::Gpu;

use super::common::*;
use crate::context::{AdapterChoice, Context};
use crate::models::ewam::WeightFile;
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
    if batches.contains(&0) || vl_tokens == 0 {
        return Err(Error::arg(
            "tune",
            "--batch/--vl-tokens",
            "every value must be >= 1",
        ));
    }
    let file = WeightFile::open(weights)?;
    let text_len = if file.config().video.cross_attn {
        16
    } else {
        0
    };
    check_sizes(file.config(), "tune", batches, vl_tokens, text_len, &[1])?;
    let ctx = Context::with_choice(choice)?;
    println!(
        "adapter: {} (precision {})",
        ctx.describe(),
        ctx.precision()
    );
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    for &batch in batches {
        let shape = crate::PlanShape {
            batch,
            vl_tokens,
            text_len: if engine.config().video.cross_attn {
                16
            } else {
                0
            },
            max_steps: crate::DEFAULT_MAX_STEPS,
        };
        engine.build_plan(shape, Default::default())?;
    }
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
