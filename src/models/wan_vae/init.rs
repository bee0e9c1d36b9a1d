//! Random-weight Wan2.2 VAE directories (`ewam init-weights --vae-out DIR`):
//! what diffusers' `save_pretrained` writes (`config.json`,
//! `diffusion_pytorch_model.safetensors`), loadable by diffusers and by the
//! engine, for demos and tests. Convolution weights are U(-sqrt(3/fan_in),
//! sqrt(3/fan_in)) (variance 1/fan_in: activations stay O(1) through the
//! residual stacks), norm gammas 1 + 0.1 U(-1, 1), biases 0.02 U(-1, 1).

use std::collections::BTreeMap;
use std::path::Path;

use ewam_kernels::{Dtype, Error, Result};

use super::config::WanVaeConfig;
use super::weights::{schema, WEIGHTS_FILE};
use crate::files::stfile::write_atomic;
use crate::models::ewam::checkpoint::write_random;
use crate::models::ewam::schema::{Init, TensorSpec};

/// The files a VAE directory holds, in writing order.
pub const FILES: [&str; 2] = ["config.json", WEIGHTS_FILE];

/// How a tensor of the checkpoint is initialised, from its name and shape.
fn init_of(name: &str, shape: &[usize]) -> Init {
    match (name.rsplit('.').next().unwrap_or(""), shape.len()) {
        ("bias", _) => Init::Bias,
        (_, 1) => Init::Norm,
        // Channel RMS-norm gammas are stored [C, 1, 1] (or [C, 1, 1, 1]).
        (_, _) if shape[1..].iter().all(|&d| d == 1) && name.contains("norm") => Init::Norm,
        _ => Init::Matrix {
            fan_in: shape[1..].iter().product::<usize>().max(1),
        },
    }
}

/// Write a random VAE of `cfg` into `dir` (created if missing; the caller
/// has checked it may write [`FILES`] there). Returns the tensor bytes.
pub fn write_vae(
    cfg: &WanVaeConfig,
    seed: u64,
    dtype: Dtype,
    dir: &Path,
    progress: bool,
) -> Result<u64> {
    cfg.validate()?;
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    write_atomic(&dir.join("config.json"), cfg.to_json().as_bytes())?;
    let specs: Vec<TensorSpec> = schema(cfg)
        .into_iter()
        .map(|(name, shape)| TensorSpec {
            init: init_of(&name, &shape),
            name,
            shape,
        })
        .collect();
    let mut meta = BTreeMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    write_random(
        &specs,
        &meta,
        seed,
        dtype,
        &dir.join(WEIGHTS_FILE),
        progress,
    )
}
