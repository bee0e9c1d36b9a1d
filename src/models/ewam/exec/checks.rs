//! The non-finite checks of a call: the flag slots are reset before it
//! (`reset_checks`), the tail's checks count each sample's non-finite
//! outputs and, in plans that check activations, the step list's checks
//! keep each sample's first non-finite (step, block, stream); after it
//! `sample_checks` turns the slots into one `Result` per sample.

use ewam_kernels::check::NONE;
use ewam_kernels::{Error, Result};

use super::super::plan::Plan;
use crate::context::Context;

/// Output names in the order of their slots (`Bufs::checks`).
const OUTPUTS: [&str; 3] = ["action", "video.future_latent", "phase"];

impl Plan {
    /// Counts to 0, first-activation slots to [`NONE`].
    pub(super) fn reset_checks(&self, ctx: &Context) -> Result<()> {
        let b = self.shape.batch;
        let mut slots = vec![0u32; 4 * b];
        slots[3 * b..].fill(NONE);
        ctx.write_bytes(&self.t(&self.bufs.checks)?, bytemuck::cast_slice(&slots))
    }

    /// Per sample: `Ok` when its outputs are finite, else an
    /// [`Error::NonFinite`] naming them.
    pub(super) fn sample_checks(&self, ctx: &Context) -> Result<Vec<Result<()>>> {
        let slots = ctx.download_u32(&self.t(&self.bufs.checks)?)?;
        Ok((0..self.shape.batch)
            .map(|s| self.sample_check(&slots, s))
            .collect())
    }

    fn sample_check(&self, slots: &[u32], s: usize) -> Result<()> {
        let (b, cfg) = (self.shape.batch, &self.cfg);
        let lens = [cfg.chunk_len(), cfg.future_latent_len(), 1];
        let bad: Vec<(usize, u32)> = (0..3)
            .map(|i| (i, slots[i * b + s]))
            .filter(|&(_, c)| c > 0)
            .collect();
        if bad.is_empty() {
            return Ok(());
        }
        let counts: Vec<String> = bad
            .iter()
            .map(|&(i, c)| format!("`{}` holds {c} NaN/Inf of {}", OUTPUTS[i], lens[i]))
            .collect();
        let first = slots[3 * b + s];
        let origin = if !self.options.check_activations {
            "run with --check-activations (or EWAM_CHECK_ACTIVATIONS=1) to find the first \
             block that went non-finite"
                .to_string()
        } else if first == NONE {
            "the residual streams stayed finite after every block (the heads or the flow \
             update went non-finite)"
                .to_string()
        } else {
            let per_step = 2 * cfg.layers as u32;
            let (step, rest) = (first / per_step, first % per_step);
            let stream = ["video", "action"][(rest % 2) as usize];
            let block = rest / 2;
            format!(
                "first non-finite activations: step {step}, block {block}, {stream} stream \
                 (after `{stream}.blocks.{block}`)"
            )
        };
        Err(Error::NonFinite {
            outputs: bad.iter().map(|&(i, _)| OUTPUTS[i].to_string()).collect(),
            samples: vec![s],
            message: format!(
                "sample {s} of {b}: output {}; {origin}",
                counts.join(", output ")
            ),
        })
    }
}

/// One error for a call whose samples' checks are `checks`: `Ok` when
/// every sample is finite, else the bad samples' errors merged.
pub fn merge(checks: Vec<Result<()>>) -> Result<()> {
    let (mut outputs, mut samples, mut messages) = (Vec::new(), Vec::new(), Vec::new());
    for c in checks {
        match c {
            Ok(()) => {}
            Err(Error::NonFinite {
                outputs: o,
                samples: s,
                message,
            }) => {
                for name in o {
                    if !outputs.contains(&name) {
                        outputs.push(name);
                    }
                }
                samples.extend(s);
                messages.push(message);
            }
            Err(e) => return Err(e),
        }
    }
    if samples.is_empty() {
        return Ok(());
    }
    Err(Error::NonFinite {
        outputs,
        samples,
        message: messages.join("; "),
    })
}
