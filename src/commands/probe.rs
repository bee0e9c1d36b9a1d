//! `ewam probe`: the attention-routing analysis of one call, written as
//! CSV, JSON and PNG files ([`crate::analysis`]).

use std::path::PathBuf;

use super::infer::CallFiles;
use crate::context::{AdapterChoice, Context};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::WeightFile;
use crate::Result;

/// Arguments of `ewam probe`.
#[derive(clap::Args, Debug, Clone)]
pub struct ProbeArgs {
    #[command(flatten)]
    pub call: CallFiles,
    /// Output folder (an existing one, or created in an existing folder).
    #[arg(long, value_name = "DIR", default_value = crate::analysis::probe::DEFAULT_OUT)]
    pub out: PathBuf,
    /// Replace (or remove stale) regular files of an earlier probe in --out.
    #[arg(long)]
    pub force: bool,
    /// Extra stages besides the thirds, e.g. `0-9,10-19,20-29` (blocks
    /// 0-based, inclusive).
    #[arg(long, value_name = "RANGES")]
    pub stages: Option<String>,
    /// Also run the call with sources hidden from action queries in a block
    /// range, e.g. `future@10-19` (sources: vl, vl_text, vl_image,
    /// condition, future, video, action; several joined by commas;
    /// repeatable, all united into one intervened call), and report the
    /// change.
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub intervene: Vec<String>,
    /// Write the post-rope K/V of a stream (condition, future, action, vl)
    /// in a block range at every step of the baseline call to
    /// `DIR/kv-SOURCE-FIRST-LAST.safetensors`, e.g. `future@10-19`.
    #[arg(long, value_name = "SOURCE@FIRST-LAST")]
    pub capture: Option<String>,
    /// Also run the call with the action queries reading the K/V of a
    /// capture file (from another call of this model) instead of the live
    /// ones, and report the change.
    #[arg(long, value_name = "FILE")]
    pub inject: Option<PathBuf>,
}

/// `ewam probe`: check every argument, run, render, and only then write
/// `--out`.
pub fn run(choice: &AdapterChoice, args: &ProbeArgs) -> Result<()> {
    use crate::analysis::probe::{self, ProbeSpec, Provenance};
    let file = WeightFile::open(&args.call.weights)?;
    let cfg = file.config().clone();
    let capture = args
        .capture
        .as_deref()
        .map(|c| crate::models::ewam::call::KvCapture::parse(c, cfg.layers, "--capture"))
        .transpose()?;
    let inject = match &args.inject {
        Some(p) => Some((
            p.display().to_string(),
            std::sync::Arc::new(crate::models::ewam::call::KvData::read(p, &cfg)?),
        )),
        None => None,
    };
    let spec = ProbeSpec::new(
        &cfg,
        args.call.steps,
        args.stages.as_deref(),
        &args.intervene,
    )?
    .with_kv(&cfg, capture, inject)?;
    let names = spec.file_names();
    let mut inputs: Vec<(&str, &std::path::Path)> = vec![
        ("--weights", &args.call.weights),
        ("--inputs", &args.call.inputs),
    ];
    inputs.extend(args.inject.iter().map(|p| ("--inject", p.as_path())));
    crate::files::outfile::check(&crate::files::outfile::Output {
        command: "probe",
        flag: "--out",
        target: crate::files::outfile::Target::Dir(&args.out, &names),
        force: args.force,
        inputs: &inputs,
    })?;
    let inputs = Inputs::read(&args.call.inputs, &cfg, args.call.seed)?;
    let ctx = Context::with_choice(choice)?;
    let engine = crate::models::ewam::Engine::new(ctx, &file, true)?;
    let provenance = Provenance {
        weights: args.call.weights.display().to_string(),
        inputs: args.call.inputs.display().to_string(),
        seed: args.call.seed,
    };
    let result = probe::run(&engine, &inputs, spec, provenance)?;
    print!("{}", result.report());
    let written = result.write(&args.out)?;
    println!(
        "
wrote {} files to {}:",
        written.len(),
        args.out.display()
    );
    for p in &written {
        if let Some(n) = p.file_name() {
            println!("  {}", n.to_string_lossy());
        }
    }
    Ok(())
}
