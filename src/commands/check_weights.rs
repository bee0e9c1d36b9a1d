//! `ewam check-weights`: a scan of a weights file for NaN and infinite values.

use std::path::PathBuf;

use crate::models::ewam::WeightFile;
use crate::Result;

/// Arguments of `ewam check-weights`.
#[derive(clap::Args, Debug, Clone)]
pub struct CheckWeightsArgs {
    /// Weights file (safetensors with `ewam.config` metadata).
    #[arg(value_name = "FILE")]
    pub weights: PathBuf,
}

/// `ewam check-weights`: every tensor holding NaN/Inf on stdout, rc 1 when any.
/// `ewam check-weights`.
pub fn run(a: &CheckWeightsArgs) -> Result<()> {
    let path = a.weights.as_path();
    let file = WeightFile::open(path)?;
    let bad = crate::models::ewam::finite::scan(&file)?;
    for t in &bad {
        println!("{}", crate::models::ewam::finite::describe(t));
    }
    if bad.is_empty() {
        println!(
            "{}: all {} tensors finite",
            path.display(),
            file.tensors().len()
        );
    }
    crate::models::ewam::finite::verdict(&file, &bad)
}
