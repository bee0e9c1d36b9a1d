//! What one policy call is asked for and what it returns, shared by the CPU
//! reference and the GPU executor.
//!
//! Attention sources (SPEC section 8, [`super::visibility`]), in telemetry
//! order: `0 vl_text, 1 vl_image, 2 condition, 3 future, 4 action`.
//! `Outputs::allocation` is `[B, steps, layers, 5]`: for the action queries of
//! block l at step j, the softmax mass on each source summed over all action
//! queries (state, chunk, registers) and heads, normalised to sum 1.
//! `Outputs::allocation_queries` is `[B, steps, layers, 4, 5]`: the same for
//! every query stream (condition, future, action, VL; SPEC section 8), whose
//! action row is `allocation`.
//!
//! An [`Intervention`] hides sources from the ACTION queries in blocks
//! `first_block..=last_block`; their softmax renormalises over what remains
//! and hidden sources get 0 allocation. Other queries are never affected.

use crate::models::ewam::flow::Rtc;
use crate::models::ewam::Config;
use crate::{Error, Result};

/// Relative L2 error of every output of the f16 path (matrix units: f16
/// operands, f32 accumulation, weights held as f16) against the f32 path,
/// which the fixtures hold to 1e-4 against float64. Measured on the seven
/// fixtures (GEMM and attention on the matrix units) at 6e-5 to 1.5e-3 (the
/// worst is `phase`, one value per sample; the bidirectional fixture's worst
/// 2.9e-4, `attention.allocation_queries` 7e-5 to 9e-5); see
/// docs/DECISIONS.md, "Precision".
pub const F16_REL_L2: f64 = 5e-3;

pub use super::visibility::{KvSource, Source};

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

/// Parse a block range `FIRST-LAST` or `BLOCK` (0-based, inclusive) of a
/// model with `layers` blocks; the error says which part is wrong: not a
/// number, reversed, or outside the blocks.
pub fn parse_block_range(
    range: &str,
    layers: usize,
) -> std::result::Result<(usize, usize), String> {
    let num = |t: &str| {
        t.trim()
            .parse::<usize>()
            .map_err(|_| format!("`{t}` is not a block index"))
    };
    let (first, last) = match range.split_once('-') {
        Some((a, b)) => (num(a)?, num(b)?),
        None => {
            let b = num(range)?;
            (b, b)
        }
    };
    if first > last {
        return Err(format!(
            "block range {first}-{last} is reversed: the first block must not come after the last (did you mean {last}-{first}?)"
        ));
    }
    if last >= layers {
        return Err(format!(
            "block range {first}-{last} is outside the model's blocks 0-{}",
            layers.saturating_sub(1)
        ));
    }
    Ok((first, last))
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
        let (first, last) = parse_block_range(range, layers).map_err(bad)?;
        let i = Intervention {
            sources,
            first_block: first,
            last_block: last,
        };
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

/// Which K/V to capture: a stream in blocks `first_block..=last_block`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KvCapture {
    pub source: KvSource,
    pub first_block: usize,
    pub last_block: usize,
}

impl KvCapture {
    /// Parse `SOURCE@FIRST-LAST` (sources condition, future, action, vl).
    pub fn parse(spec: &str, layers: usize, arg: &str) -> Result<KvCapture> {
        let bad = |m: String| Error::arg(arg, spec, m);
        let (name, range) = spec
            .split_once('@')
            .ok_or_else(|| bad("expected SOURCE@FIRST-LAST, e.g. future@10-19".into()))?;
        let source = KvSource::parse(name.trim()).ok_or_else(|| {
            bad(format!(
                "unknown source `{name}`; expected condition, future, action or vl"
            ))
        })?;
        let (first_block, last_block) = parse_block_range(range, layers).map_err(bad)?;
        Ok(KvCapture {
            source,
            first_block,
            last_block,
        })
    }

    pub fn blocks(&self) -> usize {
        self.last_block + 1 - self.first_block
    }
}

/// Captured post-rope K/V, in the live layout of its stream so that it can be
/// injected back: `data [steps, blocks, rows, ld]` where row r holds K at
/// elements `k_offset..k_offset + heads*head_dim` and V right after it.
/// Streams computed once per call (VL, the isolated condition frame) have
/// `steps == 1` and are read at every step.
#[derive(Debug, Clone, PartialEq)]
pub struct KvData {
    pub capture: KvCapture,
    pub per_step: bool,
    pub steps: usize,
    pub rows: usize,
    pub ld: usize,
    pub k_offset: usize,
    pub data: Vec<f32>,
}

/// Options of one policy call.
#[derive(Debug, Clone, PartialEq)]
pub struct CallOptions {
    /// Flow steps N (>= 1).
    pub steps: usize,
    /// Return `attention.allocation` and `attention.allocation_queries`.
    pub telemetry: bool,
    pub interventions: Vec<Intervention>,
    pub rtc: Option<Rtc>,
    /// Return the post-rope K/V of a stream in a block range at every step.
    pub capture: Option<KvCapture>,
    /// Let action queries read these K/V (from another call) instead of the
    /// live ones, in the captured blocks.
    pub inject: Option<std::sync::Arc<KvData>>,
}

impl Default for CallOptions {
    fn default() -> Self {
        CallOptions {
            steps: 5,
            telemetry: false,
            interventions: Vec::new(),
            rtc: None,
            capture: None,
            inject: None,
        }
    }
}

impl CallOptions {
    /// Check the options against the model.
    pub fn validate(&self, cfg: &Config) -> Result<()> {
        if self.steps == 0 {
            return Err(Error::arg("call", "--steps", "must be >= 1"));
        }
        let max = crate::models::ewam::bounds::MAX_STEPS;
        if self.steps > max {
            return Err(Error::arg(
                "call",
                "--steps",
                format!("{} is over the bound {max}", self.steps),
            ));
        }
        for i in &self.interventions {
            i.validate(cfg.layers)?;
        }
        if let Some(r) = &self.rtc {
            r.validate(cfg.action.chunk)?;
        }
        for (arg, c) in [
            ("--capture", self.capture),
            ("--inject", self.inject.as_ref().map(|k| k.capture)),
        ] {
            if let Some(c) = c {
                if c.first_block > c.last_block || c.last_block >= cfg.layers {
                    return Err(Error::arg(
                        "call",
                        arg,
                        format!(
                            "blocks {}-{} outside the model's 0-{}",
                            c.first_block,
                            c.last_block,
                            cfg.layers - 1
                        ),
                    ));
                }
            }
        }
        if let Some(k) = &self.inject {
            if k.per_step && k.steps < self.steps {
                return Err(Error::arg(
                    "call",
                    "--inject",
                    format!(
                        "holds {} steps of {} K/V, the call runs {}",
                        k.steps,
                        k.capture.source.name(),
                        self.steps
                    ),
                ));
            }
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
    /// `[B, steps, layers, 4, 5]` (query streams condition, future, action,
    /// VL) with `allocation`.
    pub allocation_queries: Option<Vec<f32>>,
    /// The captured K/V when `CallOptions::capture` asked for it.
    pub captured: Option<KvData>,
    /// The subtask decoder's output (models with one, SPEC section 12).
    pub subtask: Option<Subtask>,
}

/// The subtask decoder's greedy output of a call.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Subtask {
    /// `[B, max_tokens]`: generated ids, `-1` after the end.
    pub tokens: Vec<i32>,
    /// `[B]`: ids generated before the end.
    pub length: Vec<i32>,
}

impl Subtask {
    /// Sample `b`'s generated ids, up to its end.
    pub fn ids(&self, b: usize) -> &[i32] {
        let max_tokens = self.tokens.len() / self.length.len().max(1);
        &self.tokens[b * max_tokens..][..self.length[b] as usize]
    }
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
