//! Wan2.2 VAE weights.
