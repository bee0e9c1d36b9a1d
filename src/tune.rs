//! The on-device autotuner: for each launch class a plan uses (kernel
//! family, shape, dtype, precision), the fastest candidate that passes a
//! self-check, measured on this adapter and cached on disk.
//!
//! The tuner knows no kernel family: a launch class is an
//! [`ewam_kernels::gpu::Tunable`] that names its candidates (the GEMM
//! family's matrix-unit override sets, skinny kernels and split-K factors,
//! or its SIMT tiles; the attention family's override sets), runs its
//! self-check problem against the CPU reference and builds its timing
//! problem on the class's own shape (`kernels/gemm_tune.rs`,
//! `kernels/attention/tune.rs`). A launch with an automatic strategy asks
//! the context ([`ewam_kernels::Gpu::tuned`]); the context's [`Tuner`]
//! answers from its table, or, when measuring is allowed and the class is
//! new, measures: every candidate first runs the self-check and is dropped
//! if it disagrees (drivers do ship broken paths), then is timed, with GPU
//! timestamps around its pass where the adapter has them (else on the host
//! clock around the submit); the fastest wins. Without an entry the fixed
//! heuristics decide. Each entry carries the winner's name and parameters.
//!
//! `EWAM_TUNE`: unset or `cached` uses entries already on disk and measures
//! nothing (so results never depend on a measurement taken in this run);
//! `quick` (2 timed runs) or `full` (5) measure classes that have no entry;
//! `off` ignores the cache. `ewam tune` measures a model's classes and prints
//! the table. The cache is `$EWAM_TUNE_CACHE`, else `$EWAM_CACHE/tune.json`
//! (default `~/.cache/ewam/tune.json`), keyed by adapter, driver and engine
//! version.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ewam_kernels::gpu::{Timed, Tunable};
use ewam_kernels::{Error, Result};
use serde::{Deserialize, Serialize};

use crate::context::Context;
use crate::files::stfile;

/// What the tuner may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TuneMode {
    /// Heuristics only; the cache is not read.
    Off,
    /// Cached entries; nothing measured.
    Cached,
    /// Measure new classes, 2 timed runs per candidate.
    Quick,
    /// Measure new classes, 5 timed runs per candidate.
    Full,
}

impl TuneMode {
    /// From `EWAM_TUNE` (unset: [`TuneMode::Cached`]).
    pub fn from_env() -> Result<TuneMode> {
        match std::env::var("EWAM_TUNE").ok().as_deref() {
            None | Some("") | Some("cached") => Ok(TuneMode::Cached),
            Some("off") => Ok(TuneMode::Off),
            Some("quick") => Ok(TuneMode::Quick),
            Some("full") => Ok(TuneMode::Full),
            Some(other) => Err(Error::arg(
                "EWAM_TUNE",
                other,
                "expected off, cached, quick or full",
            )),
        }
    }

    fn reps(self) -> usize {
        match self {
            TuneMode::Full => 5,
            _ => 2,
        }
    }

    fn measures(self) -> bool {
        matches!(self, TuneMode::Quick | TuneMode::Full)
    }
}

/// One candidate's result.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Trial {
    pub strategy: String,
    /// Best time of the timed runs (ms); `None` when the self-check failed.
    pub ms: Option<f64>,
    /// Worst error of the self-check, or why it failed.
    pub check: String,
}

impl Trial {
    fn new(strategy: &str, ms: Option<f64>, check: Result<f64>) -> Trial {
        Trial {
            strategy: strategy.to_string(),
            ms,
            check: match check {
                Ok(e) => format!("ok (worst abs {e:.1e})"),
                Err(e) => format!("rejected: {e}"),
            },
        }
    }
}

/// The winner of one launch class and every trial.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Entry {
    /// The winner's name, which its family parses back.
    pub strategy: String,
    /// The parameters the name stands for.
    #[serde(default)]
    pub params: BTreeMap<String, u32>,
    pub ms: f64,
    /// How the trials were timed: `gpu timestamps` or `host clock`.
    #[serde(default)]
    pub timing: String,
    pub trials: Vec<Trial>,
}

/// The cache file: entries per adapter key.
#[derive(Debug, Default, Serialize, Deserialize)]
struct CacheFile {
    adapters: BTreeMap<String, BTreeMap<String, Entry>>,
}

/// The tuner of one context.
pub struct Tuner {
    mode: TuneMode,
    path: PathBuf,
    adapter: String,
    table: Mutex<BTreeMap<String, Entry>>,
    /// Measurements taken by this process (for `ewam tune`'s report).
    measured: Mutex<Vec<String>>,
}

impl std::fmt::Debug for Tuner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tuner")
            .field("mode", &self.mode)
            .field("path", &self.path)
            .finish()
    }
}

/// The adapter key of the cache: name, driver, driver info, engine version.
pub fn adapter_key(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} | {} {} | ewam {}",
        info.name,
        info.driver,
        info.driver_info,
        env!("CARGO_PKG_VERSION")
    )
}

/// The cache file: `EWAM_TUNE_CACHE` if set, else `tune.json` in the
/// engine's cache folder.
pub fn default_path() -> PathBuf {
    match std::env::var_os("EWAM_TUNE_CACHE") {
        Some(p) => PathBuf::from(p),
        None => crate::cache::cache_dir(None).join("tune.json"),
    }
}

impl Tuner {
    /// A tuner for `adapter` with the cache at `path` (its entries for this
    /// adapter loaded unless `mode` is off; a missing file is an empty cache,
    /// an unreadable one an error naming it).
    pub fn new(mode: TuneMode, path: &Path, info: &wgpu::AdapterInfo) -> Result<Tuner> {
        let adapter = adapter_key(info);
        let table = if mode == TuneMode::Off {
            BTreeMap::new()
        } else {
            read_cache(path)?
                .adapters
                .remove(&adapter)
                .unwrap_or_default()
        };
        Ok(Tuner {
            mode,
            path: path.to_path_buf(),
            adapter,
            table: Mutex::new(table),
            measured: Mutex::new(Vec::new()),
        })
    }

    pub fn mode(&self) -> TuneMode {
        self.mode
    }

    /// Every entry for this adapter, by shape-class key.
    pub fn entries(&self) -> BTreeMap<String, Entry> {
        self.table.lock().map(|t| t.clone()).unwrap_or_default()
    }

    /// Keys measured by this process.
    pub fn measured(&self) -> Vec<String> {
        self.measured.lock().map(|m| m.clone()).unwrap_or_default()
    }

    /// The winner of `class`: cached, or measured when the mode allows
    /// (errors of a measurement fall back to the heuristics, with a line on
    /// stderr naming the class).
    pub fn lookup(&self, ctx: &Context, class: &dyn Tunable) -> Option<String> {
        if self.mode == TuneMode::Off {
            return None;
        }
        let key = class.key();
        if let Some(e) = self.table.lock().ok()?.get(&key) {
            return Some(e.strategy.clone());
        }
        if !self.mode.measures() {
            return None;
        }
        match self.measure(ctx, class) {
            Ok(e) => Some(e.strategy),
            Err(err) => {
                eprintln!("ewam tune: {key}: {err}; using the fixed heuristics");
                None
            }
        }
    }

    /// Self-check and time every candidate of `class`, record and save the
    /// winner.
    pub fn measure(&self, ctx: &Context, class: &dyn Tunable) -> Result<Entry> {
        let cands = class.candidates(ctx);
        self.measure_candidates(ctx, class, &cands)
    }

    /// Self-check and time `cands` of `class`, record and save the winner.
    pub fn measure_candidates(
        &self,
        ctx: &Context,
        class: &dyn Tunable,
        cands: &[String],
    ) -> Result<Entry> {
        let mut trials = Vec::new();
        let mut how = "";
        for c in cands {
            let check = class.check(ctx, c);
            let ms = match &check {
                Ok(_) => {
                    let (ms, h) = time(ctx, &class.timing(ctx, c)?, self.mode.reps())?;
                    how = h;
                    Some(ms)
                }
                Err(_) => None,
            };
            trials.push(Trial::new(c, ms, check));
        }
        self.record(class, trials, how)
    }

    /// Pick the fastest trial that passed, record it and save the cache.
    fn record(&self, class: &dyn Tunable, trials: Vec<Trial>, how: &str) -> Result<Entry> {
        let key = class.key();
        let best = trials
            .iter()
            .filter_map(|t| t.ms.map(|ms| (ms, t.strategy.clone())))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .ok_or_else(|| Error::Internal(format!("{key}: no candidate passed the self-check")))?;
        let entry = Entry {
            params: class.params(&best.1),
            strategy: best.1,
            ms: best.0,
            timing: how.to_string(),
            trials,
        };
        self.table
            .lock()
            .map_err(|_| Error::Internal("tuner table poisoned".into()))?
            .insert(key.clone(), entry.clone());
        if let Ok(mut m) = self.measured.lock() {
            m.push(key);
        }
        self.save()?;
        Ok(entry)
    }

    /// Write this adapter's entries into the cache file (other adapters'
    /// entries kept), atomically: under an exclusive lock of `tune.json.lock`
    /// (concurrent tuners on one cache merge their entries in turn), through
    /// a temporary file created exclusively ([`stfile::write_atomic`]).
    pub fn save(&self) -> Result<()> {
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(stfile::io_err(dir))?;
        }
        // Held until the file is in place (dropped at the end of the call).
        let _lock = CacheLock::acquire(self.path.with_extension("json.lock"))?;
        let mut file = read_cache(&self.path)?;
        // Merged: another tuner's entries of this adapter stay unless this
        // one measured the same class again.
        let slot = file.adapters.entry(self.adapter.clone()).or_default();
        slot.extend(self.entries());
        let json = serde_json::to_string_pretty(&file)
            .map_err(|e| Error::Internal(format!("tune cache: {e}")))?;
        stfile::write_atomic(&self.path, json.as_bytes())
    }

    /// The table `ewam tune` prints.
    pub fn report(&self) -> String {
        let mut s = format!("tuner cache {} ({})\n", self.path.display(), self.adapter);
        for (key, e) in self.entries() {
            s.push_str(&format!(
                "{key:<44} -> {:<36} {:>9.3} ms ({})\n",
                e.strategy, e.ms, e.timing
            ));
            for t in &e.trials {
                let ms = t.ms.map_or("-".into(), |m| format!("{m:.3} ms"));
                s.push_str(&format!("    {:<36} {:>12}  {}\n", t.strategy, ms, t.check));
            }
        }
        s
    }
}

/// The cache's lock: `tune.json.lock`, created exclusively (never through a
/// symbolic link) and removed when dropped. A tuner waits while another
/// holds it; a lock older than [`CacheLock::STALE`] is a dead tuner's and is
/// taken over.
struct CacheLock(PathBuf);

impl CacheLock {
    const STALE: std::time::Duration = std::time::Duration::from_secs(60);

    fn acquire(path: PathBuf) -> Result<CacheLock> {
        let start = std::time::Instant::now();
        loop {
            let created = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path);
            match created {
                Ok(_) => return Ok(CacheLock(path)),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let age = std::fs::symlink_metadata(&path)
                        .and_then(|m| m.modified())
                        .ok()
                        .and_then(|t| t.elapsed().ok());
                    if age.is_some_and(|a| a > Self::STALE) {
                        let _ = std::fs::remove_file(&path);
                    } else if start.elapsed() > Self::STALE {
                        return Err(Error::File {
                            path,
                            message: "tuner cache lock held for over 60 s by another tuner \
                                      (delete it if no `ewam` is running)"
                                .into(),
                        });
                    }
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                Err(source) => return Err(Error::Io { path, source }),
            }
        }
    }
}

impl Drop for CacheLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn read_cache(path: &Path) -> Result<CacheFile> {
    if std::fs::symlink_metadata(path).is_err_and(|e| e.kind() == std::io::ErrorKind::NotFound) {
        return Ok(CacheFile::default());
    }
    let bytes = crate::files::read(path).map_err(|e| match e {
        Error::File { message, .. } => cache_error(path, message),
        other => other,
    })?;
    parse_cache(path, &bytes)
}

/// An error of the tuner cache at `path`, saying how to start over.
fn cache_error(path: &Path, message: String) -> Error {
    Error::File {
        path: path.to_path_buf(),
        message: format!("tuner cache: {message} (delete it to start over)"),
    }
}

/// The tuner cache held in `bytes` (`path` names it in errors); its
/// adapters' entry counts are [`cache_adapters`]'. No file access (the fuzz
/// target `tune_cache` drives it).
fn parse_cache(path: &Path, bytes: &[u8]) -> Result<CacheFile> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| cache_error(path, format!("not UTF-8 text ({e})")))?;
    serde_json::from_str(text).map_err(|e| cache_error(path, e.to_string()))
}

/// Parse a tuner cache from `bytes` as [`Tuner::new`] reads `path`: the
/// number of entries of each adapter key, or the error naming the file.
pub fn cache_adapters(path: &Path, bytes: &[u8]) -> Result<BTreeMap<String, usize>> {
    let file = parse_cache(path, bytes)?;
    Ok(file
        .adapters
        .iter()
        .map(|(k, v)| (k.clone(), v.len()))
        .collect())
}

/// Best time (ms) of `reps` runs of `t` after one warm-up, and how it was
/// timed: GPU timestamps at the beginning and end of the pass where the
/// adapter has them, else the host clock around submit and wait.
fn time(ctx: &Context, t: &Timed, reps: usize) -> Result<(f64, &'static str)> {
    ctx.run("tune warm-up", &t.dispatches)?;
    let (mut best, mut stamps) = (f64::INFINITY, false);
    for _ in 0..reps.max(1) {
        let (ms, s) = ctx.time_pass("tune", &t.dispatches)?;
        best = best.min(ms);
        stamps = s;
    }
    Ok((
        best,
        if stamps {
            "gpu timestamps"
        } else {
            "host clock"
        },
    ))
}
