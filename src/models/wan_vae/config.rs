//! Wan2.2 VAE config (diffusers `config.json`).
