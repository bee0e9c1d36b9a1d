//! `ewam check-weights`: a scan of a checkpoint for NaN and infinite values:
//! a policy weights file, a Qwen3-VL checkpoint directory, a Wan2.2 VAE
//! directory, or a bundle directory (all three parts).

use std::path::{Path, PathBuf};

use crate::files::checkpoint::Checkpoint;
use crate::files::finite;
use crate::models::ewam::WeightFile;
use crate::models::qwen3vl::weights::{self as vl, Checkpoint as VlCheckpoint};
use crate::models::wan_vae::weights::{self as vae, VaeDir};
use crate::{Error, Result};

/// Arguments of `ewam check-weights`.
#[derive(clap::Args, Debug, Clone)]
pub struct CheckWeightsArgs {
    /// A policy weights file (safetensors with `ewam.config` metadata), or a
    /// directory: a Qwen3-VL checkpoint, a Wan2.2 VAE (diffusers) or a
    /// bundle (ewam.safetensors, vl/, vae/).
    #[arg(value_name = "PATH")]
    pub weights: PathBuf,
}

/// Scan one opened checkpoint: every tensor holding NaN/Inf on stdout; the
/// error naming them when any.
fn scan(what: &str, ck: &Checkpoint) -> Result<Result<()>> {
    let bad = finite::scan(ck)?;
    for t in &bad {
        println!("{}", finite::describe(t));
    }
    if bad.is_empty() {
        println!(
            "{} ({what}): all {} tensors finite",
            ck.label().display(),
            ck.tensors().len()
        );
    }
    Ok(finite::verdict(ck, &bad))
}

/// One opened checkpoint and what it is.
type Part = (&'static str, Box<dyn std::ops::Deref<Target = Checkpoint>>);

/// The checkpoints at `path`.
fn open_all(path: &Path) -> Result<Vec<Part>> {
    if !path.is_dir() {
        return Ok(vec![("policy", Box::new(WeightFile::open(path)?))]);
    }
    let has = |d: &Path, names: &[&str]| names.iter().any(|n| d.join(n).is_file());
    let is_vl = |d: &Path| has(d, &[vl::SINGLE_FILE, vl::INDEX_FILE]);
    let is_vae = |d: &Path| has(d, &[vae::WEIGHTS_FILE, vae::INDEX_FILE]);
    if path.join(crate::bundle::POLICY_FILE).is_file() {
        let b = crate::bundle::Bundle::open(path)?;
        let (vl, vae) = b.front_checkpoints()?;
        return Ok(vec![
            ("policy", Box::new(b.policy)),
            ("Qwen3-VL", Box::new(vl)),
            ("Wan2.2 VAE", Box::new(vae)),
        ]);
    }
    if is_vl(path) {
        return Ok(vec![("Qwen3-VL", Box::new(VlCheckpoint::open(path)?))]);
    }
    if is_vae(path) {
        return Ok(vec![("Wan2.2 VAE", Box::new(VaeDir::open(path)?))]);
    }
    Err(Error::File {
        path: path.to_path_buf(),
        message: format!(
            "a directory with no {}, {} or {}: not a bundle, Qwen3-VL checkpoint or Wan2.2 VAE",
            crate::bundle::POLICY_FILE,
            vl::SINGLE_FILE,
            vae::WEIGHTS_FILE
        ),
    })
}

/// `ewam check-weights`: every part scanned, every tensor holding NaN/Inf
/// on stdout; the first part's error at fault (rc 1) when any.
pub fn run(a: &CheckWeightsArgs) -> Result<()> {
    let mut first = Ok(());
    for (what, ck) in open_all(&a.weights)? {
        let verdict = scan(what, &ck)?;
        if first.is_ok() {
            first = verdict;
        }
    }
    first
}
