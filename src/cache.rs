//! The on-disk cache (`--cache DIR`, else `$EWAM_CACHE`, `$XDG_CACHE_HOME/ewam`
//! or `~/.cache/ewam`): the random preset weights, checkpoints and bundles
//! the demo, the benches and the tuner write once and reuse, and the
//! tuner's table (`tune.json`).

use std::path::{Path, PathBuf};

use ewam_kernels::Dtype;

use crate::bundle::Bundle;
use crate::models::ewam::{Config, WeightFile};
use crate::models::qwen3vl::config::Qwen3VlConfig;
use crate::{Error, Result};

/// The cache directory of the demo's weights.
pub fn cache_dir(explicit: Option<PathBuf>) -> PathBuf {
    if let Some(d) = explicit {
        return d;
    }
    if let Some(d) = std::env::var_os("EWAM_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("ewam");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache").join("ewam"),
        None => std::env::temp_dir().join("ewam-cache"),
    }
}

/// Random weights of a preset in the cache, written on first use.
pub fn cached_weights(
    dir: &std::path::Path,
    preset: &str,
    seed: u64,
    dtype: Dtype,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let path = dir.join(format!("{preset}-seed{seed}-{dtype}.safetensors"));
    // Opened only when a regular file (a FIFO would block the open); one
    // that does not load is rewritten, but never a link, device or anything
    // else that is not a regular file.
    if std::fs::metadata(&path).is_ok_and(|m| m.is_file()) && WeightFile::open(&path).is_ok() {
        return Ok(path);
    }
    crate::files::outfile::check_out_file("weights cache", "--cache", &path, true, &[])?;
    let cfg = Config::preset(preset)?;
    eprintln!(
        "demo: writing random `{preset}` weights to {} (once)",
        path.display()
    );
    crate::models::ewam::init_weights(&cfg, seed, dtype, &path, true)?;
    Ok(path)
}

/// The random checkpoint of a preset in the cache, written on first use.
pub fn cached_checkpoint(dir: &Path, preset: &str, seed: u64, dtype: Dtype) -> Result<PathBuf> {
    let path = dir.join(format!("qwen3vl-{preset}-seed{seed}-{dtype}"));
    if crate::models::qwen3vl::weights::Checkpoint::open(&path).is_ok() {
        return Ok(path);
    }
    let cfg = Qwen3VlConfig::preset(preset)?;
    eprintln!(
        "bench-vl: writing a random `{preset}` Qwen3-VL checkpoint to {} (once)",
        path.display()
    );
    crate::models::qwen3vl::init::write_checkpoint(&cfg, seed, dtype, &path, true)?;
    Ok(path)
}

/// The random bundle of `preset` in `cache`, written on first use (into a
/// temporary directory renamed into place, so an interrupted write never
/// leaves a half bundle behind).
pub fn cached_bundle(cache: &Path, preset: &str, seed: u64) -> Result<PathBuf> {
    let dir = cache.join(format!("bundle-{preset}-seed{seed}-f32"));
    if Bundle::open(&dir).is_ok() {
        return Ok(dir);
    }
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    if std::fs::symlink_metadata(&dir).is_ok() {
        return Err(Error::arg(
            "demo",
            "--cache",
            format!(
                "{} exists but is not a loadable bundle; remove it to have the demo write a fresh one",
                dir.display()
            ),
        ));
    }
    std::fs::create_dir_all(cache).map_err(io(cache))?;
    let partial = cache.join(format!(
        ".bundle-{preset}-seed{seed}-f32.partial-{}",
        std::process::id()
    ));
    eprintln!(
        "demo: writing a random `{preset}` bundle to {} (once)",
        dir.display()
    );
    let cleanup = |e: Error| {
        let _ = std::fs::remove_dir_all(&partial);
        e
    };
    crate::bundle::write_random(preset, seed, Dtype::F32, &partial).map_err(cleanup)?;
    if let Err(e) = std::fs::rename(&partial, &dir) {
        let _ = std::fs::remove_dir_all(&partial);
        // Another demo may have finished the same bundle first.
        if Bundle::open(&dir).is_err() {
            return Err(io(&dir)(e));
        }
    }
    Ok(dir)
}
