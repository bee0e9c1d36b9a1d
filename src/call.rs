//! What one policy call is asked for and what it returns, shared by the CPU
//! reference and the GPU executor.
//!
//! Attention sources (SPEC section 8), in telemetry order:
//! `0 vl_text, 1 vl_image, 2 condition, 3 future, 4 action`.
//! `Outputs::allocation` is `[B, steps, layers, 5]`: for the action queries of
//! block l at step j, the softmax mass on each source summed over all action
//! queries (state, chunk, registers) and heads, normalised to sum 1.
//!
//! An [`Intervention`] hides sources from the ACTION queries in blocks
//! `first_block..=last_block`; their softmax renormalises over what remains
//! and hidden sources get 0 allocation. Other queries are never affected.

use crate::flow::Rtc;
use crate::model::Config;
use crate::{Error, Result};

pub use ewam_kernels::attention::Source;

/// Parse a source group name as used by `--intervene`: `vl_text`,
/// `vl_image`, `vl` (both), `condition`, `future`, `video`
/// (condition + future), `action`.
pub fn parse_source_group(s: &str) -> Option<&'static [Source]> {
    Some(match s {
        "vl_text" => &[Source::VlText],
        "vl_image" => &[Source::VlImage],
        "vl" => &[Source::VlText, Source::VlImage],
        "condition" => &[Source::Condition],
        "future" => &[Source::Future],
        "video" => &[Source::Condition, Source::Future],
        "action" => &[Source::Action],
        _ => return None,
    })
}

/// Hide `sources` (indexed by [`Source::index`]) from action queries in
/// blocks `first_block..=last_block`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Intervention {
    pub sources: [bool; 5],
    pub first_block: usize,
    pub last_block: usize,
}

impl Intervention {
    /// Parse `SOURCE[,SOURCE...]@FIRST-LAST` or `SOURCE@BLOCK` (blocks
    /// 0-based, inclusive) against a model with `layers` blocks.
    pub fn parse(spec: &str, layers: usize) -> Result<Intervention> {
        let bad = |m: String| Error::arg("--intervene", spec, m);
        let (names, range) = spec
            .split_once('@')
            .ok_or_else(|| bad("expected SOURCE@FIRST-LAST, e.g. future@10-19".into()))?;
        let mut sources = [false; 5];
        for n in names.split(',') {
            let group = parse_source_group(n.trim()).ok_or_else(|| {
                bad(format!(
                    "unknown source `{n}`; expected vl, vl_text, vl_image, condition, future, video or action"
                ))
            })?;
            for s in group {
                sources[s.index()] = true;
            }
        }
        let num = |t: &str| {
            t.trim()
                .parse::<usize>()
                .map_err(|_| bad(format!("`{t}` is not a block index")))
        };
        let (first, last) = match range.split_once('-') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => {
                let b = num(range)?;
                (b, b)
            }
        };
        let i = Intervention {
            sources,
            first_block: first,
            last_block: last,
        };
        i.validate(layers).map_err(|_| {
            bad(format!(
                "block range {first}-{last} is outside the model's blocks 0-{}",
                layers.saturating_sub(1)
            ))
        })?;
        Ok(i)
    }

    pub fn validate(&self, layers: usize) -> Result<()> {
        if self.first_block > self.last_block || self.last_block >= layers {
            return Err(Error::arg(
                "intervention",
                "blocks",
                format!(
                    "{}-{} is not a range within the model's blocks 0-{}",
                    self.first_block,
                    self.last_block,
                    layers.saturating_sub(1)
                ),
            ));
        }
        Ok(())
    }

    pub fn covers(&self, block: usize) -> bool {
        (self.first_block..=self.last_block).contains(&block)
    }
}

/// Which sources the action queries of `block` may not read (union of all
/// interventions covering it).
pub fn hidden_sources(interventions: &[Intervention], block: usize) -> [bool; 5] {
    let mut h = [false; 5];
    for i in interventions.iter().filter(|i| i.covers(block)) {
        for (h, &s) in h.iter_mut().zip(&i.sources) {
            *h |= s;
        }
    }
    h
}

/// Options of one policy call.
#[derive(Debug, Clone, PartialEq)]
pub struct CallOptions {
    /// Flow steps N (>= 1).
    pub steps: usize,
    /// Return `attention.allocation`.
    pub telemetry: bool,
    pub interventions: Vec<Intervention>,
    pub rtc: Option<Rtc>,
}

impl Default for CallOptions {
    fn default() -> Self {
        CallOptions {
            steps: 5,
            telemetry: false,
            interventions: Vec::new(),
            rtc: None,
        }
    }
}

impl CallOptions {
    /// Check the options against the model.
    pub fn validate(&self, cfg: &Config) -> Result<()> {
        if self.steps == 0 {
            return Err(Error::arg("call", "--steps", "must be >= 1"));
        }
        for i in &self.interventions {
            i.validate(cfg.layers)?;
        }
        if let Some(r) = &self.rtc {
            r.validate(cfg.action.chunk)?;
        }
        Ok(())
    }
}

/// The result of one policy call for a batch of B samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Outputs {
    pub batch: usize,
    pub steps: usize,
    /// `[B, chunk, action_dim]`
    pub action: Vec<f32>,
    /// `[B, C, future_frames, H, W]`
    pub future_latent: Vec<f32>,
    /// `[B]`
    pub phase: Vec<f32>,
    /// `[B, steps, layers, 5]` when telemetry was asked for.
    pub allocation: Option<Vec<f32>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intervention_specs_parse() {
        let i = Intervention::parse("future@10-19", 30).unwrap();
        assert_eq!(i.sources, [false, false, false, true, false]);
        assert_eq!((i.first_block, i.last_block), (10, 19));
        let i = Intervention::parse("vl,video@2", 3).unwrap();
        assert_eq!(i.sources, [true, true, true, true, false]);
        assert_eq!((i.first_block, i.last_block), (2, 2));
    }

    #[test]
    fn bad_intervention_specs_name_the_argument() {
        for spec in [
            "pixels@0-1",
            "future@0-3",
            "future@2-1",
            "future",
            "future@a-b",
        ] {
            let e = Intervention::parse(spec, 3).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains("--intervene") && msg.contains(spec), "{msg}");
        }
    }

    #[test]
    fn hidden_sources_are_the_union_over_covering_interventions() {
        let a = Intervention::parse("future@0-1", 3).unwrap();
        let b = Intervention::parse("vl_text@1-2", 3).unwrap();
        assert_eq!(
            hidden_sources(&[a, b], 0),
            [false, false, false, true, false]
        );
        assert_eq!(
            hidden_sources(&[a, b], 1),
            [true, false, false, true, false]
        );
        assert_eq!(
            hidden_sources(&[a, b], 2),
            [true, false, false, false, false]
        );
    }
}
