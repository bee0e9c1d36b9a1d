//! A front end's work in the policy call's command buffer: the models that
//! compute the VL hidden states (Qwen3-VL) and, with a bundle, the condition
//! latent (the Wan2.2 VAE encoder) on the device (SPEC section 11) run
//! first, and their outputs are copied into the plan's `vl.hidden` and
//! `video.cond_latent`, so neither leaves the device.

use ewam_kernels::{Dispatch, Error, Result, Tensor};

use super::super::plan::Plan;

/// Dispatches recorded before the policy call and where they leave the VL
/// hidden states.
pub struct Front<'a> {
    /// The front end's launches, in order (one compute pass).
    pub dispatches: Vec<&'a Dispatch>,
    /// Per sample: its hidden states `[source_layers, N, vl.dim]` f32,
    /// written by `dispatches`.
    pub hidden: Vec<Tensor>,
    /// Per sample its condition latent `[1, latent_channels, h, w]` f32
    /// (one frame), written by `dispatches`; empty: the inputs' own
    /// `video.cond_latent` is used.
    pub cond: Vec<Tensor>,
}

impl Plan {
    /// Check that `front` writes what this plan reads.
    pub(super) fn check_front(&self, front: &Front<'_>) -> Result<()> {
        let g = self.geom();
        let want = [self.cfg.vl.source_layers, g.n, self.cfg.vl.dim];
        if front.hidden.len() != g.b {
            return Err(Error::arg(
                "plan",
                "front end",
                format!(
                    "{} samples of hidden states for a batch of {}",
                    front.hidden.len(),
                    g.b
                ),
            ));
        }
        for (bi, h) in front.hidden.iter().enumerate() {
            if h.shape != want || h.dtype != ewam_kernels::Dtype::F32 {
                return Err(Error::shape(
                    format!("front end, sample {bi}"),
                    "vl.hidden",
                    format!("{want:?} f32 (source_layers, VL tokens, vl.dim)"),
                    &h.shape,
                ));
            }
        }
        if front.cond.is_empty() {
            return Ok(());
        }
        let v = &self.cfg.video;
        let want = [1, v.latent_channels, v.latent_height, v.latent_width];
        if front.cond.len() != g.b || v.cond_frames != 1 {
            return Err(Error::arg(
                "plan",
                "front end",
                format!(
                    "{} condition latents (one frame each) for a batch of {} with \
                     video.cond_frames = {}",
                    front.cond.len(),
                    g.b,
                    v.cond_frames
                ),
            ));
        }
        for (bi, c) in front.cond.iter().enumerate() {
            if c.shape != want || c.dtype != ewam_kernels::Dtype::F32 {
                return Err(Error::shape(
                    format!("front end, sample {bi}"),
                    "video.cond_latent",
                    format!("{want:?} f32 (the VAE's latent of the canvas)"),
                    &c.shape,
                ));
            }
        }
        Ok(())
    }

    /// The front end's pass, then its hidden states copied layer by layer
    /// into the plan's layer-major `vl.hidden [source_layers, B, N, D]` and
    /// its condition latents into `video.cond_latent [B, C, 1, h, w]`.
    pub(super) fn record_front(
        &self,
        enc: &mut wgpu::CommandEncoder,
        front: &Front<'_>,
    ) -> Result<()> {
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("front end"),
                timestamp_writes: None,
            });
            for d in &front.dispatches {
                d.record(&mut pass);
            }
        }
        let g = self.geom();
        let dst = self.t(&self.bufs.vl_hidden)?;
        let per = (g.n * self.cfg.vl.dim * 4) as u64;
        for (bi, src) in front.hidden.iter().enumerate() {
            for l in 0..self.cfg.vl.source_layers {
                enc.copy_buffer_to_buffer(
                    &src.buffer,
                    src.offset + l as u64 * per,
                    &dst.buffer,
                    dst.offset + (l * g.b + bi) as u64 * per,
                    per,
                );
            }
        }
        let dst = self.t(&self.bufs.cond_latent)?;
        let per = (self.cfg.cond_latent_len() * 4) as u64;
        for (bi, src) in front.cond.iter().enumerate() {
            enc.copy_buffer_to_buffer(
                &src.buffer,
                src.offset,
                &dst.buffer,
                dst.offset + bi as u64 * per,
                per,
            );
        }
        Ok(())
    }
}
