//! The Wan2.2 VAE (diffusers `AutoencoderKLWan`, TI2V-5B layout): config,
//! weights and the plain CPU references of the encoder and the decoder.

pub mod config;
pub mod dec_forward;
pub mod decoder_ref;
pub mod engine;
pub mod forward;
pub mod init;
pub mod reference;
pub mod weights;
