//! CPU reference of the Wan2.2 VAE encoder.
