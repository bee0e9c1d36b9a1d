//! The options of `ewam serve` ([`ServeOptions`], the defaults and bounds of
//! its flags) and their validation: the checks that need no model run before
//! the port is bound, those against the model's configuration before the
//! plans are built.

use std::path::PathBuf;
use std::time::Duration;

use super::backend::observation::{self, Limits};
use super::backend::{pixels, Config, Rtc};
use crate::pipeline::front;
use crate::{Error, Result};

/// Default VL rows every observation is padded to: the paper's longest
/// sequence (85 text + 120 image tokens) rounded up.
pub const DEFAULT_VL_TOKENS: usize = 256;
/// Default most text-context rows (cross-attention models only).
pub const DEFAULT_MAX_TEXT_LEN: usize = 512;
/// msgpack framing and key overhead allowed on top of the largest observation.
pub const MESSAGE_SLACK: usize = 64 * 1024;
/// Default `--read-timeout-s`: a message (or request head) stalled this long closes.
pub const DEFAULT_READ_TIMEOUT: Duration = Duration::from_secs(30);
/// Default `--idle-timeout-s`: a connection without any frame this long closes.
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_secs(300);
/// Default `--max-connections`.
pub const DEFAULT_MAX_CONNECTIONS: usize = 64;
/// Longest timeout accepted (one week).
pub const MAX_TIMEOUT_S: f64 = 7.0 * 24.0 * 3600.0;
/// Most connections accepted for `--max-connections` (about the descriptors
/// a process may hold).
pub const MAX_CONNECTIONS: usize = 1 << 20;

/// Options of [`Server::start`](super::Server::start) (the `ewam serve` flags).
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub host: String,
    /// 0 picks a free port (see [`Server::local_addr`](super::Server::local_addr)).
    pub port: u16,
    pub steps: usize,
    pub max_batch: usize,
    pub batch_window: Duration,
    /// Plan VL rows: every observation's VL sequence is padded to this.
    pub vl_tokens: usize,
    pub max_text_len: usize,
    /// `None`: sized for the largest valid observation.
    pub max_message_bytes: Option<usize>,
    pub rtc: Option<Rtc>,
    /// A message begun but not completed closes after this long without a byte.
    pub read_timeout: Duration,
    /// A connection closes after this long without a frame (requests, pings).
    pub idle_timeout: Duration,
    /// Most WebSocket connections at once; more get HTTP 503.
    pub max_connections: usize,
    /// Print one line per connection opened and closed.
    pub verbose: bool,
    /// A Qwen3-VL checkpoint directory: accept pixel observations.
    pub vl: Option<PathBuf>,
    /// Most cached VL results (0: no cache).
    pub vl_cache: usize,
    /// Most bytes the VL cache holds (device hidden states plus host keys).
    pub vl_cache_bytes: u64,
    /// A Wan2.2 VAE directory (a bundle's `vae/`, with [`Self::vl`]): the
    /// condition latent of pixel observations comes from the camera image.
    pub vae: Option<PathBuf>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            host: "127.0.0.1".into(),
            port: 8000,
            steps: 5,
            max_batch: 8,
            batch_window: Duration::from_millis(2),
            vl_tokens: DEFAULT_VL_TOKENS,
            max_text_len: DEFAULT_MAX_TEXT_LEN,
            max_message_bytes: None,
            rtc: None,
            read_timeout: DEFAULT_READ_TIMEOUT,
            idle_timeout: DEFAULT_IDLE_TIMEOUT,
            max_connections: DEFAULT_MAX_CONNECTIONS,
            verbose: false,
            vl: None,
            vl_cache: front::DEFAULT_VL_CACHE,
            vl_cache_bytes: front::DEFAULT_VL_CACHE_BYTES,
            vae: None,
        }
    }
}

/// A timeout flag's value in seconds: finite, > 0, at most [`MAX_TIMEOUT_S`].
pub fn timeout_seconds(flag: &str, value: f64) -> Result<Duration> {
    if !(value.is_finite() && value > 0.0 && value <= MAX_TIMEOUT_S) {
        return Err(Error::arg(
            "serve",
            flag,
            format!("{value} must be > 0 and at most {MAX_TIMEOUT_S} s (one week)"),
        ));
    }
    Ok(Duration::from_secs_f64(value))
}

impl ServeOptions {
    pub(super) fn limits(&self) -> Limits {
        Limits {
            vl_tokens: self.vl_tokens,
            max_text_len: self.max_text_len,
            rtc: self.rtc.is_some(),
        }
    }

    /// The message size limit in force for model `cfg` (by default the
    /// largest valid observation, with both images at their largest when
    /// the server has a front end, plus [`MESSAGE_SLACK`]).
    pub fn message_limit(&self, cfg: &Config) -> usize {
        self.max_message_bytes.unwrap_or_else(|| {
            let front = if self.vl.is_some() {
                pixels::MAX_FRONT_BYTES
            } else {
                0
            };
            observation::largest_observation_bytes(cfg, &self.limits()) + front + MESSAGE_SLACK
        })
    }

    /// The checks that need no model (run before binding).
    pub(super) fn validate_server(&self) -> Result<()> {
        let bad = |arg: &str, m: String| Err(Error::arg("serve", arg, m));
        if self.steps == 0 {
            return bad("--steps", "must be >= 1".into());
        }
        if self.max_batch == 0 {
            return bad("--max-batch", "must be >= 1".into());
        }
        if self.vl_tokens == 0 {
            return bad("--vl-tokens", "must be >= 1".into());
        }
        if self.vae.is_some() && self.vl.is_none() {
            return bad(
                "--bundle",
                "a VAE front end needs the Qwen3-VL one too (ServeOptions::vae without vl)".into(),
            );
        }
        if !(1..=MAX_CONNECTIONS).contains(&self.max_connections) {
            return bad(
                "--max-connections",
                format!(
                    "{} must be between 1 and {MAX_CONNECTIONS}",
                    self.max_connections
                ),
            );
        }
        for (flag, t) in [
            ("--read-timeout-s", self.read_timeout),
            ("--idle-timeout-s", self.idle_timeout),
        ] {
            timeout_seconds(flag, t.as_secs_f64())?;
        }
        Ok(())
    }

    pub(super) fn validate(&self, cfg: &Config) -> Result<()> {
        self.validate_server()?;
        if cfg.video.cross_attn && self.max_text_len == 0 {
            return Err(Error::arg("serve", "--max-text-len", "must be >= 1"));
        }
        if let Some(r) = &self.rtc {
            r.validate(cfg.action.chunk)?;
        }
        Ok(())
    }
}
