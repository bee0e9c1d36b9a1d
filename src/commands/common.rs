//! What several commands share: a preset's weights and dtype, the call-shape
//! bounds check of their flags, the real-time chunking flags, and whether an
//! output path may be written.

use std::path::PathBuf;

use ewam_kernels::Dtype;

use crate::cache::{cache_dir, cached_weights};
use crate::models::ewam::flow::{Rtc, RtcMode};
use crate::models::ewam::Config;
use crate::{Error, Result};

/// Real-time chunking (SPEC section 7) against the observation's
/// `rtc.prefix`/`rtc.delay` (`infer`: the inputs file's arrays; `serve`:
/// an observation's `rtc/prefix` and `rtc/delay`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RtcArgs {
    /// Real-time chunking against the observation's `rtc.prefix`/`rtc.delay`
    /// (`rtc/prefix`, `rtc/delay` on the server): inpaint or guided.
    #[arg(long, value_name = "MODE")]
    pub rtc: Option<String>,
    /// RTC execution horizon s (required with --rtc).
    #[arg(long, value_name = "S")]
    pub rtc_horizon: Option<usize>,
    /// Guided RTC weight clip beta (default 5).
    #[arg(long, value_name = "B")]
    pub rtc_beta: Option<f64>,
}

impl RtcArgs {
    /// The RTC options of `--rtc MODE --rtc-horizon S [--rtc-beta B]`
    /// (`command` names the subcommand in errors).
    pub fn options(&self, command: &str) -> Result<Option<Rtc>> {
        let (mode, horizon, beta) = (self.rtc.as_deref(), self.rtc_horizon, self.rtc_beta);
        Ok(match (mode, horizon, beta) {
            (None, None, None) => None,
            (None, _, _) => {
                return Err(Error::arg(
                    command,
                    "--rtc-horizon/--rtc-beta",
                    "given without --rtc inpaint|guided",
                ))
            }
            (Some(mode), horizon, beta) => {
                let mode = RtcMode::parse(mode).map_err(|_| {
                    Error::arg(
                        command,
                        "--rtc",
                        format!("`{mode}`: expected inpaint or guided"),
                    )
                })?;
                let horizon = horizon.ok_or_else(|| {
                    Error::arg(
                        command,
                        "--rtc-horizon",
                        "required with --rtc (the execution horizon s)",
                    )
                })?;
                if mode == RtcMode::Inpaint && beta.is_some() {
                    return Err(Error::arg(
                        command,
                        "--rtc-beta",
                        "applies to --rtc guided only",
                    ));
                }
                Some(Rtc {
                    mode,
                    horizon,
                    beta: beta.unwrap_or(5.0),
                })
            }
        })
    }
}

/// The weights file of a preset (random, cached in `cache`) or `weights`.
/// A preset's weight dtype: `--dtype`, else bf16 for `paper`, f32 otherwise.
pub fn preset_dtype(cmd: &str, preset: &str, dtype: Option<&str>) -> Result<Dtype> {
    match dtype {
        Some(d) => Dtype::parse_weight(d)
            .map_err(|_| Error::arg(cmd, "--dtype", format!("`{d}`: expected f32, f16 or bf16"))),
        None if preset == "paper" => Ok(Dtype::BF16),
        None => Ok(Dtype::F32),
    }
}

pub fn preset_weights(
    cmd: &str,
    preset: &str,
    weights: Option<PathBuf>,
    dtype: Option<String>,
    cache: Option<PathBuf>,
) -> Result<PathBuf> {
    let dtype = preset_dtype(cmd, preset, dtype.as_deref())?;
    match weights {
        Some(w) => Ok(w),
        None => {
            if !["small", "paper", "tiny"].contains(&preset) {
                return Err(Error::arg(
                    cmd,
                    "--preset",
                    format!("`{preset}`: expected small, paper or tiny"),
                ));
            }
            cached_weights(&cache_dir(cache), preset, 0, dtype)
        }
    }
}

/// Check a command's call-shape flags (`--batch`, `--vl-tokens`, `--steps`,
/// each list at its largest) against [`crate::models::ewam::bounds`] before any
/// weights are uploaded or buffers allocated.
pub fn check_sizes(
    cfg: &Config,
    command: &str,
    batches: &[usize],
    vl_tokens: usize,
    text_len: usize,
    steps: &[usize],
) -> Result<()> {
    let most = |v: &[usize]| v.iter().copied().max().unwrap_or(1);
    let shape = crate::models::ewam::bounds::Shape {
        batch: ("--batch", most(batches)),
        vl_tokens: ("--vl-tokens", vl_tokens),
        text_len: ("text rows", text_len),
        steps: ("--steps", most(steps).max(crate::DEFAULT_MAX_STEPS)),
    };
    crate::models::ewam::bounds::check_shape(cfg, command, &shape)
}

pub use crate::files::outfile::check_out_file as check_out;

/// Check that `init-weights` may write the files `names` in `dir` (`flag`).
pub fn check_dir_out(flag: &str, dir: &std::path::Path, names: &[&str], force: bool) -> Result<()> {
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    crate::files::outfile::check(&crate::files::outfile::Output {
        command: "init-weights",
        flag,
        target: crate::files::outfile::Target::Dir(dir, &names),
        force,
        inputs: &[],
    })
}

/// Peak resident memory of this process, if the OS says.
pub fn host_peak_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}
