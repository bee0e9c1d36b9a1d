//! A bundle (SPEC section 11): one directory with everything that turns a
//! camera image, an instruction and the robot state into actions.
//!
//! ```text
//! BUNDLE/
//!   ewam.safetensors        the policy (sections 2 and 5)
//!   vl/                     a Qwen3-VL checkpoint (transformers save_pretrained)
//!   vae/                    a Wan2.2 AutoencoderKLWan (diffusers save_pretrained)
//! ```
//!
//! [`Bundle::open`] reads the three configurations (not the tensors: each
//! engine loads its own) and checks that the parts agree: the Qwen3-VL text
//! width and layer count against the policy's `vl.dim` and
//! `vl.source_layers`, the VAE's `z_dim` against `video.latent_channels`,
//! and one condition frame (`video.cond_frames = 1`: the VAE encodes the
//! one camera image as one causal first frame). Each mismatch is an error
//! naming both files and both values.

use std::path::{Path, PathBuf};

use ewam_kernels::Dtype;

use crate::models::ewam::checkpoint::WeightFile;
use crate::models::ewam::config::{AttentionMask, Config};
use crate::models::qwen3vl::config::Qwen3VlConfig;
use crate::models::wan_vae::config::WanVaeConfig;
use crate::{Error, Result};

/// The policy's file in a bundle.
pub const POLICY_FILE: &str = "ewam.safetensors";
/// The Qwen3-VL checkpoint's directory in a bundle.
pub const VL_DIR: &str = "vl";
/// The VAE's directory in a bundle.
pub const VAE_DIR: &str = "vae";

/// An opened bundle: its parts' paths and configurations.
#[derive(Debug)]
pub struct Bundle {
    pub dir: PathBuf,
    /// `ewam.safetensors`, opened (header and config; tensors are read by
    /// the engine).
    pub policy: WeightFile,
    pub vl_dir: PathBuf,
    pub vl: Qwen3VlConfig,
    pub vae_dir: PathBuf,
    pub vae: WanVaeConfig,
}

fn missing(dir: &Path, part: &str, what: &str) -> Error {
    Error::arg(
        "bundle",
        "--bundle",
        format!(
            "{}: no `{part}` ({what}; a bundle holds {POLICY_FILE}, {VL_DIR}/ and {VAE_DIR}/)",
            dir.display()
        ),
    )
}

impl Bundle {
    /// Open `dir` and check that its parts agree.
    pub fn open(dir: &Path) -> Result<Bundle> {
        if !dir.is_dir() {
            return Err(Error::arg(
                "bundle",
                "--bundle",
                format!("{}: not a directory", dir.display()),
            ));
        }
        let policy_path = dir.join(POLICY_FILE);
        let vl_dir = dir.join(VL_DIR);
        let vae_dir = dir.join(VAE_DIR);
        if !policy_path.is_file() {
            return Err(missing(dir, POLICY_FILE, "the policy's weights file"));
        }
        if !vl_dir.join("config.json").is_file() {
            return Err(missing(dir, "vl/config.json", "the Qwen3-VL checkpoint"));
        }
        if !vae_dir.join("config.json").is_file() {
            return Err(missing(dir, "vae/config.json", "the Wan2.2 VAE"));
        }
        let policy = WeightFile::open(&policy_path)?;
        let vl = Qwen3VlConfig::load(&vl_dir.join("config.json"))?;
        let vae = WanVaeConfig::load(&vae_dir.join("config.json"))?;
        check_parts(dir, policy.config(), &vl, &vae)?;
        Ok(Bundle {
            dir: dir.to_path_buf(),
            policy,
            vl_dir,
            vl,
            vae_dir,
            vae,
        })
    }

    /// The policy's configuration.
    pub fn config(&self) -> &Config {
        self.policy.config()
    }

    /// `--check-weights` on a bundle: every part scanned for NaN and Inf
    /// (the policy, Qwen3-VL, the VAE), one error per part at fault.
    pub fn check_weights(&self) -> Result<()> {
        crate::files::finite::check(&self.policy)?;
        let (vl, vae) = self.front_checkpoints()?;
        crate::files::finite::check(&vl)?;
        crate::files::finite::check(&vae)
    }

    /// The front end's checkpoints, opened and checked against the configs
    /// this bundle read (headers only).
    pub fn front_checkpoints(
        &self,
    ) -> Result<(
        crate::models::qwen3vl::weights::Checkpoint,
        crate::models::wan_vae::weights::VaeDir,
    )> {
        let vl =
            crate::models::qwen3vl::weights::Checkpoint::open_with(&self.vl_dir, self.vl.clone())?;
        let vae =
            crate::models::wan_vae::weights::VaeDir::open_with(&self.vae_dir, self.vae.clone())?;
        Ok((vl, vae))
    }

    /// The camera canvas `(height, width)` the VAE encodes: 16 latent
    /// pixels per side of the policy's condition latent.
    pub fn canvas(&self) -> (usize, usize) {
        canvas(self.config(), &self.vae)
    }
}

/// The camera canvas `(height, width)` that `vae` encodes into the
/// policy's condition latent: `scale_factor_spatial` pixels per latent
/// pixel of each side.
pub fn canvas(policy: &Config, vae: &WanVaeConfig) -> (usize, usize) {
    let v = &policy.video;
    let s = vae.scale_factor_spatial;
    (s * v.latent_height, s * v.latent_width)
}

/// The checks of [`Bundle::open`] on configurations already read.
pub fn check_parts(
    dir: &Path,
    policy: &Config,
    vl: &Qwen3VlConfig,
    vae: &WanVaeConfig,
) -> Result<()> {
    let d = dir.display();
    let t = &vl.text;
    let pairs = [
        (
            "vl/config.json text_config.hidden_size",
            t.hidden_size,
            "vl.dim",
            policy.vl.dim,
        ),
        (
            "vl/config.json text_config.num_hidden_layers",
            t.num_hidden_layers,
            "vl.source_layers",
            policy.vl.source_layers,
        ),
        (
            "vae/config.json z_dim",
            vae.z_dim,
            "video.latent_channels",
            policy.video.latent_channels,
        ),
        (
            "the frames the VAE encodes from one image",
            1,
            "video.cond_frames",
            policy.video.cond_frames,
        ),
    ];
    for (part, got, field, want) in pairs {
        if got != want {
            return Err(Error::arg(
                "bundle",
                "--bundle",
                format!(
                    "{d}: the parts disagree: {part} = {got}, but {POLICY_FILE}'s {field} = {want}"
                ),
            ));
        }
    }
    Ok(())
}

/// The regular files directly in `dir` (none when it cannot be read): the
/// inputs a command must never overwrite when it reads a checkpoint
/// directory.
pub fn dir_files(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files
}

/// Every file a bundle command reads: `ewam.safetensors` and the files of
/// `vl/` and `vae/` (protected from being overwritten by its outputs).
pub fn input_files(dir: &Path) -> Vec<PathBuf> {
    let mut files = vec![dir.join(POLICY_FILE)];
    files.extend(dir_files(&dir.join(VL_DIR)));
    files.extend(dir_files(&dir.join(VAE_DIR)));
    files
}

/// The files `ewam init-weights --bundle-out` writes, relative to the
/// bundle directory.
pub fn files() -> Vec<String> {
    let mut names = vec![POLICY_FILE.to_string()];
    names.extend(
        crate::models::qwen3vl::init::FILES
            .iter()
            .map(|f| format!("{VL_DIR}/{f}")),
    );
    names.extend(
        crate::models::wan_vae::init::FILES
            .iter()
            .map(|f| format!("{VAE_DIR}/{f}")),
    );
    names
}

/// Write a random bundle of `preset` (the policy, a Qwen3-VL checkpoint with
/// the small embedded tokenizer, a VAE) into `dir`, created if missing. The
/// caller checks the output paths ([`files`]). Every part takes `seed`, so
/// a bundle holds the files `init-weights --out --vl-out --vae-out` writes
/// with the same seed. Returns the tensor bytes
/// written per part (policy, VL, VAE).
pub fn write_random(preset: &str, seed: u64, dtype: Dtype, dir: &Path) -> Result<[u64; 3]> {
    write_random_with(preset, (AttentionMask::Asymmetric, false), seed, dtype, dir)
}

/// [`write_random`] with the policy's attention mask set to `variant.0`
/// and, when `variant.1`, a subtask decoder
/// ([`crate::models::ewam::SubtaskConfig::preset`]) that reads the bundle's
/// Qwen3-VL embedding (the policy file holds none).
pub fn write_random_with(
    preset: &str,
    (mask, subtask): (AttentionMask, bool),
    seed: u64,
    dtype: Dtype,
    dir: &Path,
) -> Result<[u64; 3]> {
    let mut cfg = Config::preset(preset)?;
    cfg.attention_mask = mask;
    if subtask {
        cfg.subtask = Some(crate::models::ewam::SubtaskConfig::preset(
            preset, cfg.vl.dim,
        ));
    }
    let vl = Qwen3VlConfig::preset(preset)?;
    let vae = WanVaeConfig::preset(preset)?;
    check_parts(dir, &cfg, &vl, &vae)?;
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let policy =
        crate::models::ewam::init_weights(&cfg, seed, dtype, &dir.join(POLICY_FILE), true)?;
    let vl_bytes =
        crate::models::qwen3vl::init::write_checkpoint(&vl, seed, dtype, &dir.join(VL_DIR), true)?;
    let vae_bytes =
        crate::models::wan_vae::init::write_vae(&vae, seed, dtype, &dir.join(VAE_DIR), true)?;
    Ok([policy, vl_bytes, vae_bytes])
}

/// A bundle's parts must agree: the VL width and layer count against the
/// policy's `vl.dim` and `vl.source_layers`.
pub fn check_vl_fits(policy: &Config, vl: &Qwen3VlConfig, vl_dir: &Path) -> Result<()> {
    let t = &vl.text;
    for (what, got, want) in [
        ("text hidden_size", t.hidden_size, ("vl.dim", policy.vl.dim)),
        (
            "text num_hidden_layers",
            t.num_hidden_layers,
            ("vl.source_layers", policy.vl.source_layers),
        ),
    ] {
        if got != want.1 {
            return Err(Error::arg(
                "front end",
                "--vl",
                format!(
                    "{}: Qwen3-VL {what} = {got}, but the policy's {} = {}",
                    vl_dir.display(),
                    want.0,
                    want.1
                ),
            ));
        }
    }
    Ok(())
}

/// The VAE's latent channels must be the policy's `video.latent_channels`.
pub fn check_vae_fits(
    policy: &Config,
    vae: &crate::models::wan_vae::config::WanVaeConfig,
    dir: &Path,
) -> Result<()> {
    if vae.z_dim != policy.video.latent_channels {
        return Err(Error::arg(
            "front end",
            "--vae",
            format!(
                "{}: the VAE's z_dim = {}, but the policy's video.latent_channels = {}",
                dir.display(),
                vae.z_dim,
                policy.video.latent_channels
            ),
        ));
    }
    Ok(())
}
