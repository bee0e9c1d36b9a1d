//! Attention-routing analysis of `attention.allocation` (SPEC section 8).
//!
//! `R [B, steps, layers, 5]` (sources vl_text, vl_image, condition, future,
//! action) is averaged over steps per block; a *stage* is a range of blocks
//! (by default the thirds: shallow, intermediate, deep, as in the paper's
//! depth-wise specialisation table) and its row is the mean over its blocks.
//! Groups: VL = vl_text + vl_image, video = condition + future.
//!
//! [`Routing`] holds one call's allocation together with the key counts of
//! every sample and the sources hidden in every block, and derives what
//! `ewam probe` reports: the token-count-normalised enrichment
//! `E_l^m = R_l^m / (|K_m| / |K|)`, per-block and per-stage means (macro
//! averages over samples, each sample first averaged over steps), the
//! step-to-step stability of the profiles, and the future-minus-image
//! handoff curve with its crossover block. `docs/DECISIONS.md` ("Probe")
//! states each definition.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::models::ewam::call::{hidden_sources, Intervention};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::Config;
use crate::{Error, Result};

/// A range of blocks, inclusive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stage {
    pub name: String,
    pub first: usize,
    pub last: usize,
}

/// The paper's thirds: shallow, intermediate, deep.
pub fn thirds(layers: usize) -> Vec<Stage> {
    let a = layers / 3;
    let b = 2 * layers / 3;
    let mut v = Vec::new();
    for (name, first, last) in [
        ("shallow", 0, a),
        ("intermediate", a, b),
        ("deep", b, layers),
    ] {
        if last > first {
            v.push(Stage {
                name: format!("{name} ({}-{})", first, last - 1),
                first,
                last: last - 1,
            });
        }
    }
    v
}

/// Parse `0-9,10-19,20-29` into stages named by their range.
pub fn parse_stages(spec: &str, layers: usize) -> Result<Vec<Stage>> {
    let bad = |m: String| Error::arg("--stages", spec, m);
    spec.split(',')
        .map(|part| {
            let (first, last) =
                crate::models::ewam::call::parse_block_range(part, layers).map_err(bad)?;
            Ok(Stage {
                name: format!("blocks {first}-{last}"),
                first,
                last,
            })
        })
        .collect()
}

/// Per-block allocation of one sample averaged over steps: `[layers][5]`.
pub fn per_block(alloc: &[f32], sample: usize, steps: usize, layers: usize) -> Vec<[f64; 5]> {
    let mut out = vec![[0.0f64; 5]; layers];
    for j in 0..steps {
        for (l, row) in out.iter_mut().enumerate() {
            let o = ((sample * steps + j) * layers + l) * 5;
            for s in 0..5 {
                row[s] += alloc[o + s] as f64 / steps as f64;
            }
        }
    }
    out
}

/// Mean of `blocks` over a stage.
pub fn stage_mean(blocks: &[[f64; 5]], stage: &Stage) -> [f64; 5] {
    let n = (stage.last + 1 - stage.first) as f64;
    let mut m = [0.0; 5];
    for row in &blocks[stage.first..=stage.last] {
        for s in 0..5 {
            m[s] += row[s] / n;
        }
    }
    m
}

/// Column names of the stage tables: the three groups, then the five sources.
pub const COLUMNS: [&str; 8] = [
    "VL",
    "video",
    "action",
    "vl_text",
    "vl_image",
    "condition",
    "future",
    "action",
];

/// The sources each column of [`COLUMNS`] sums.
const COLUMN_SOURCES: [&[usize]; 8] = [&[0, 1], &[2, 3], &[4], &[0], &[1], &[2], &[3], &[4]];

/// One allocation row in [`COLUMNS`] order (groups are sums of sources).
pub fn columns(r: &[f64; 5]) -> [f64; 8] {
    let mut c = [0.0; 8];
    for (c, srcs) in c.iter_mut().zip(COLUMN_SOURCES) {
        *c = srcs.iter().map(|&s| r[s]).sum();
    }
    c
}

/// Keys of each source an action query of each sample can see before any
/// intervention, `[vl_text, vl_image, condition, future, action]`: the
/// sample's valid VL tokens split by `vl.image_mask`, and the config's
/// condition, future and action-stream token counts (action queries see
/// every action-stream token: state, chunk and registers).
pub fn key_counts(cfg: &Config, inputs: &Inputs) -> Vec<[usize; 5]> {
    (0..inputs.batch)
        .map(|b| {
            let n = inputs.vl_lengths[b];
            let image = inputs.image_mask_of(b)[..n]
                .iter()
                .filter(|&&m| m == 1)
                .count();
            [
                n - image,
                image,
                cfg.cond_tokens(),
                cfg.future_tokens(),
                cfg.action_tokens(),
            ]
        })
        .collect()
}

/// The keys that stay visible when `hidden` sources are hidden: 0 for those.
pub fn visible_keys(keys: &[usize; 5], hidden: &[bool; 5]) -> [usize; 5] {
    let mut k = *keys;
    for (k, &h) in k.iter_mut().zip(hidden) {
        if h {
            *k = 0;
        }
    }
    k
}

/// Token-count-normalised enrichment `E = R / (|K_m| / |K|)` of one
/// allocation row, in [`COLUMNS`] order (a group's R and |K_m| are the sums
/// over its sources). `keys` are the keys the action queries can see in that
/// block ([`visible_keys`]) and `|K|` is their sum. `None` where a column has
/// no visible key: E is 0/0 there (a hidden source, or a sample without
/// text or image tokens).
pub fn enrichment(r: &[f64; 5], keys: &[usize; 5]) -> [Option<f64>; 8] {
    let total: usize = keys.iter().sum();
    let mut e = [None; 8];
    for (e, srcs) in e.iter_mut().zip(COLUMN_SOURCES) {
        let k: usize = srcs.iter().map(|&s| keys[s]).sum();
        if k > 0 {
            let rc: f64 = srcs.iter().map(|&s| r[s]).sum();
            *e = Some(rc * total as f64 / k as f64);
        }
    }
    e
}

/// Pearson correlation of two equally long vectors; `None` when either has
/// zero variance (or fewer than two values).
pub fn pearson(a: &[f64], b: &[f64]) -> Option<f64> {
    let n = a.len();
    if n < 2 || b.len() != n {
        return None;
    }
    let ma = a.iter().sum::<f64>() / n as f64;
    let mb = b.iter().sum::<f64>() / n as f64;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (dx, dy) = (x - ma, y - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        return None;
    }
    Some(sab / (saa * sbb).sqrt())
}

/// Mean of the defined values, `None` if there is none.
fn mean_defined(v: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.into_iter().flatten() {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// Step-to-step stability of the routing profiles.
#[derive(Debug, Clone, PartialEq)]
pub struct Stability {
    /// Mean over samples of each sample's mean pairwise correlation.
    pub mean: Option<f64>,
    /// The smallest correlation of any pair of steps of any sample.
    pub min: Option<f64>,
    /// Per sample: mean Pearson r over its pairs of steps.
    pub per_sample: Vec<Option<f64>>,
    /// Step pairs per sample: `steps * (steps - 1) / 2`.
    pub pairs: usize,
}

/// The first block of a stable crossover of a difference curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossover {
    /// First block l at which the difference is > 0 in blocks
    /// `l..l + min(3, layers)` (the paper's "three consecutive layers").
    pub block: usize,
    /// Fraction of blocks `block..layers` with a difference > 0.
    pub persistence: f64,
}

/// The stable crossover of `diff` (one value per block; `None` values count
/// as "not > 0"), or `None` if the curve never stays above 0 for
/// `min(3, layers)` consecutive blocks.
pub fn crossover(diff: &[Option<f64>]) -> Option<Crossover> {
    let layers = diff.len();
    let run = 3.min(layers);
    let pos = |l: usize| diff[l].is_some_and(|d| d > 0.0);
    (0..layers)
        .take_while(|&l| l + run <= layers)
        .find(|&l| (l..l + run).all(pos))
        .map(|block| Crossover {
            block,
            persistence: (block..layers).filter(|&l| pos(l)).count() as f64
                / (layers - block) as f64,
        })
}

/// One source's cell of a CSV row ([`Routing::cells`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub source: &'static str,
    pub keys: usize,
    pub total: usize,
    pub hidden: bool,
    /// R exactly as the call returned it.
    pub r: f32,
    /// E as text, empty where undefined.
    pub e: String,
}

/// One call's allocation with what is needed to interpret it.
#[derive(Debug, Clone, PartialEq)]
pub struct Routing {
    pub batch: usize,
    pub steps: usize,
    pub layers: usize,
    /// `R [B, steps, layers, 5]` as the call returned it.
    pub allocation: Vec<f32>,
    /// Per sample: keys of each source before interventions ([`key_counts`]).
    pub keys: Vec<[usize; 5]>,
    /// Per block: the sources hidden from action queries ([`hidden_sources`]).
    pub hidden: Vec<[bool; 5]>,
}

impl Routing {
    /// Check the lengths and record the hidden sources of every block.
    pub fn new(
        allocation: Vec<f32>,
        steps: usize,
        layers: usize,
        keys: Vec<[usize; 5]>,
        interventions: &[Intervention],
    ) -> Result<Routing> {
        let batch = keys.len();
        if allocation.len() != batch * steps * layers * 5 {
            return Err(Error::Internal(format!(
                "allocation has {} values, expected B {batch} x steps {steps} x layers {layers} x 5",
                allocation.len()
            )));
        }
        Ok(Routing {
            batch,
            steps,
            layers,
            allocation,
            keys,
            hidden: (0..layers)
                .map(|l| hidden_sources(interventions, l))
                .collect(),
        })
    }

    /// `R` of sample `b`, step `j`, block `l`.
    pub fn row(&self, b: usize, j: usize, l: usize) -> [f64; 5] {
        let o = ((b * self.steps + j) * self.layers + l) * 5;
        let mut r = [0.0; 5];
        for (r, &a) in r.iter_mut().zip(&self.allocation[o..o + 5]) {
            *r = a as f64;
        }
        r
    }

    /// Keys the action queries of sample `b` see in block `l`.
    pub fn visible(&self, b: usize, l: usize) -> [usize; 5] {
        visible_keys(&self.keys[b], &self.hidden[l])
    }

    /// Enrichment of sample `b`, step `j`, block `l`, in [`COLUMNS`] order.
    pub fn enrichment(&self, b: usize, j: usize, l: usize) -> [Option<f64>; 8] {
        enrichment(&self.row(b, j, l), &self.visible(b, l))
    }

    /// One CSV row per source of sample `b`, step `j`, block `l`:
    /// `(source, |K_m|, |K|, hidden, R as returned, E or "" where undefined)`.
    pub fn cells(&self, b: usize, j: usize, l: usize) -> Vec<Cell> {
        let keys = self.visible(b, l);
        let total: usize = keys.iter().sum();
        let e = self.enrichment(b, j, l);
        let o = ((b * self.steps + j) * self.layers + l) * 5;
        crate::models::ewam::call::Source::ALL
            .iter()
            .map(|src| {
                let m = src.index();
                Cell {
                    source: src.name(),
                    keys: keys[m],
                    total,
                    hidden: self.hidden[l][m],
                    r: self.allocation[o + m],
                    e: e[3 + m].map_or(String::new(), |v| v.to_string()),
                }
            })
            .collect()
    }

    /// Per-block allocation `[layers][5]`: each sample averaged over steps,
    /// then the samples averaged with equal weight.
    pub fn blocks(&self) -> Vec<[f64; 5]> {
        let mut out = vec![[0.0; 5]; self.layers];
        for b in 0..self.batch {
            for (o, row) in
                out.iter_mut()
                    .zip(per_block(&self.allocation, b, self.steps, self.layers))
            {
                for s in 0..5 {
                    o[s] += row[s] / self.batch as f64;
                }
            }
        }
        out
    }

    /// Mean enrichment of sample `b` over steps and the blocks `first..=last`,
    /// per column, over the (block, step) cells where it is defined.
    fn sample_enrichment(&self, b: usize, first: usize, last: usize) -> [Option<f64>; 8] {
        let mut out = [None; 8];
        for (c, o) in out.iter_mut().enumerate() {
            *o = mean_defined(
                (first..=last)
                    .flat_map(|l| (0..self.steps).map(move |j| (l, j)))
                    .map(|(l, j)| self.enrichment(b, j, l)[c]),
            );
        }
        out
    }

    /// Enrichment over blocks `first..=last`: per sample the mean over steps
    /// and blocks (where defined), then the mean over the samples where it is
    /// defined (equal weight).
    pub fn enrichment_over(&self, first: usize, last: usize) -> [Option<f64>; 8] {
        let per: Vec<_> = (0..self.batch)
            .map(|b| self.sample_enrichment(b, first, last))
            .collect();
        let mut out = [None; 8];
        for (c, o) in out.iter_mut().enumerate() {
            *o = mean_defined(per.iter().map(|e| e[c]));
        }
        out
    }

    /// Per-block enrichment `[layers][8]` ([`Routing::enrichment_over`] of one block).
    pub fn block_enrichment(&self) -> Vec<[Option<f64>; 8]> {
        (0..self.layers)
            .map(|l| self.enrichment_over(l, l))
            .collect()
    }

    /// Stage allocation in [`COLUMNS`] order.
    pub fn stage_allocation(&self, stage: &Stage) -> [f64; 8] {
        columns(&stage_mean(&self.blocks(), stage))
    }

    /// Stage enrichment in [`COLUMNS`] order.
    pub fn stage_enrichment(&self, stage: &Stage) -> [Option<f64>; 8] {
        self.enrichment_over(stage.first, stage.last)
    }

    /// The handoff curve: future minus vl_image allocation per block (of
    /// [`Routing::blocks`]).
    pub fn handoff(&self) -> Vec<f64> {
        self.blocks().iter().map(|r| r[3] - r[1]).collect()
    }

    /// Stable crossover of the raw handoff curve.
    pub fn crossover(&self) -> Option<Crossover> {
        crossover(&self.handoff().into_iter().map(Some).collect::<Vec<_>>())
    }

    /// Stable crossover of future minus vl_image enrichment (undefined where
    /// either is).
    pub fn enrichment_crossover(&self) -> Option<Crossover> {
        let d: Vec<Option<f64>> = self
            .block_enrichment()
            .iter()
            .map(|e| Some(e[6]? - e[4]?))
            .collect();
        crossover(&d)
    }

    /// Step-to-step stability: for each sample, the Pearson correlation of
    /// the profiles `R[b, j, :, :]` (all blocks and sources flattened,
    /// `layers * 5` values) of every pair of steps `j < k`, averaged over the
    /// pairs; then averaged over samples. Pairs where a profile is constant
    /// are left out; with one step there is no pair and it is `None`.
    pub fn stability(&self) -> Stability {
        let n = self.layers * 5;
        let profile = |b: usize, j: usize| -> Vec<f64> {
            let o = (b * self.steps + j) * n;
            self.allocation[o..o + n]
                .iter()
                .map(|&x| x as f64)
                .collect()
        };
        let mut min: Option<f64> = None;
        let per_sample: Vec<Option<f64>> = (0..self.batch)
            .map(|b| {
                let p: Vec<Vec<f64>> = (0..self.steps).map(|j| profile(b, j)).collect();
                let rs: Vec<Option<f64>> = (0..self.steps)
                    .flat_map(|j| (j + 1..self.steps).map(move |k| (j, k)))
                    .map(|(j, k)| pearson(&p[j], &p[k]))
                    .collect();
                for r in rs.iter().flatten() {
                    min = Some(min.map_or(*r, |m: f64| m.min(*r)));
                }
                mean_defined(rs)
            })
            .collect();
        Stability {
            mean: mean_defined(per_sample.iter().copied()),
            min,
            per_sample,
            pairs: self.steps * self.steps.saturating_sub(1) / 2,
        }
    }
}

/// How a [`table`] prints its cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cells {
    /// Fractions printed as percentages, one decimal.
    Percent,
    /// Differences of fractions printed as signed percentage points.
    Points,
    /// Ratios (enrichment), two decimals.
    Ratio,
}

/// One stage's row of the JSON files.
#[derive(Serialize)]
pub struct StageJson {
    name: String,
    first: usize,
    last: usize,
    /// Fractions (not percent) of VL, video and the five sources.
    allocation: BTreeMap<&'static str, f64>,
    enrichment: BTreeMap<&'static str, Option<f64>>,
}

impl StageJson {
    /// Stage `st` of the routing `r`.
    pub fn of(r: &Routing, st: &Stage) -> StageJson {
        StageJson {
            name: st.name.clone(),
            first: st.first,
            last: st.last,
            allocation: COLUMNS
                .iter()
                .copied()
                .zip(r.stage_allocation(st))
                .collect(),
            enrichment: COLUMNS
                .iter()
                .copied()
                .zip(r.stage_enrichment(st))
                .collect(),
        }
    }
}

/// A printable table with one row per stage and the [`COLUMNS`]
/// (groups, a bar, then the five sources); `None` cells print `-`.
pub fn table(rows: &[(String, [Option<f64>; 8])], cells: Cells) -> String {
    let w = rows.iter().map(|(n, _)| n.len()).max().unwrap_or(0).max(22);
    let cell = |v: Option<f64>, width: usize| -> String {
        match v {
            None => format!("{:>width$}", "-"),
            Some(v) => match cells {
                Cells::Percent => format!("{:>width$.1}", 100.0 * v),
                // No `-0.0` for a change that rounds to nothing.
                Cells::Points if (100.0 * v).abs() < 0.05 => format!("{:>width$.1}", 0.0),
                Cells::Points => format!("{:>+width$.1}", 100.0 * v),
                Cells::Ratio => format!("{v:>width$.2}"),
            },
        }
    };
    let widths = [6, 6, 6, 8, 8, 9, 7, 7];
    let mut s = format!("{:<w$}", "stage");
    for (i, (name, width)) in COLUMNS.iter().zip(widths).enumerate() {
        if i == 3 {
            s.push_str(" |");
        }
        s.push_str(&format!(" {name:>width$}"));
    }
    s.push('\n');
    for (name, row) in rows {
        s.push_str(&format!("{name:<w$}"));
        for (i, (&v, width)) in row.iter().zip(widths).enumerate() {
            if i == 3 {
                s.push_str(" |");
            }
            s.push(' ');
            s.push_str(&cell(v, width));
        }
        s.push('\n');
    }
    s
}

/// A printable stage table of per-block allocation `blocks`: percent of the
/// action queries' attention on VL / video / action, then the five sources.
pub fn stage_table(blocks: &[[f64; 5]], stages: &[Stage]) -> String {
    let rows: Vec<(String, [Option<f64>; 8])> = stages
        .iter()
        .map(|st| (st.name.clone(), columns(&stage_mean(blocks, st)).map(Some)))
        .collect();
    table(&rows, Cells::Percent)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirds_cover_every_block_once() {
        for layers in [1, 2, 3, 8, 30] {
            let st = thirds(layers);
            let covered: usize = st.iter().map(|s| s.last + 1 - s.first).sum();
            assert_eq!(covered, layers, "{st:?}");
            assert_eq!(st.last().unwrap().last, layers - 1);
        }
        assert_eq!(
            thirds(30)[1],
            Stage {
                name: "intermediate (10-19)".into(),
                first: 10,
                last: 19
            }
        );
    }

    #[test]
    fn stage_means_average_steps_and_blocks() {
        // B = 1, steps = 2, layers = 2: block 0 all on action, block 1 split.
        let alloc = [
            0., 0., 0., 0., 1., 0.2, 0.2, 0.2, 0.2, 0.2, 0., 0., 0., 0., 1., 0.4, 0., 0., 0.6, 0.,
        ];
        let b = per_block(&alloc, 0, 2, 2);
        assert!((b[1][0] - 0.3).abs() < 1e-6 && (b[1][3] - 0.4).abs() < 1e-6);
        let m = stage_mean(
            &b,
            &Stage {
                name: "all".into(),
                first: 0,
                last: 1,
            },
        );
        assert!((m[4] - 0.55).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn bad_stage_specs_name_the_argument() {
        assert!(parse_stages("0-3", 3)
            .unwrap_err()
            .to_string()
            .contains("--stages"));
        assert!(parse_stages("x", 3).is_err());
        assert_eq!(parse_stages("0-1,2", 3).unwrap().len(), 2);
    }
}
