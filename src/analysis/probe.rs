//! `ewam probe`: the paper's attention-routing analysis as one command.
//!
//! A probe runs the call with telemetry (and, with `--intervene`, the same
//! call again with those keys hidden from the action queries), derives the
//! analysis of [`crate::analysis::routing::Routing`] from each allocation and writes,
//! into one folder:
//!
//! | file | what |
//! |---|---|
//! | `allocation.csv`, `allocation.json` | per sample, step, block and source: R, the visible key counts, E; the JSON adds the stage tables, stability, handoff and crossover |
//! | `routing.png` | heatmap of the per-block allocation (blocks down, sources across, absolute 0-1 colour) |
//! | `handoff.png` | future minus VL-image allocation per block, crossover marked |
//! | `queries.csv`, `queries.json`, `routing-queries.png` | every query stream's allocation (condition, future, action, VL) with the keys it sees, its stage tables, and the VL queries' heatmap beside the action queries' ([`crate::analysis::queries`]) |
//! | `allocation-intervened.{csv,json}`, `routing-intervened.png` | the same for the intervened call (with `--intervene`); its JSON adds the per-sample action change |
//! | `kv-SOURCE-FIRST-LAST.safetensors` | with `--capture`: the baseline call's post-rope K/V of that stream in those blocks at every step |
//! | `allocation-injected.{csv,json}`, `routing-injected.png` | with `--inject FILE`: the call whose action queries read the injected K/V (the paper's counterfactual feature injection); its JSON adds the action change |
//!
//! Everything is validated, run and rendered in memory before the folder is
//! created, so bad input writes nothing. The printed report is
//! [`Probe::report`].

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::analysis::plot;
use crate::analysis::queries::{self, QueryStreams};
use crate::analysis::routing::{
    key_counts, parse_stages, table, thirds, Cells, Crossover, Routing, Stability, Stage, StageJson,
};
use crate::models::ewam::call::{CallOptions, Intervention, KvCapture, KvData, Outputs, Source};
use crate::models::ewam::io::Inputs;
use crate::models::ewam::Config;
use crate::models::ewam::Engine;
use crate::{Error, Result};

/// Default output folder of `ewam probe`.
pub const DEFAULT_OUT: &str = "probe-out";

/// Files a probe writes only for an intervened call; removed from the
/// folder by a probe without `--intervene`, so no stale file is left that
/// does not belong to the baseline beside it.
pub const INTERVENED_FILES: [&str; 3] = [
    "allocation-intervened.csv",
    "allocation-intervened.json",
    "routing-intervened.png",
];

/// The same for an injected call.
pub const INJECTED_FILES: [&str; 3] = [
    "allocation-injected.csv",
    "allocation-injected.json",
    "routing-injected.png",
];

/// The capture file name of `c`.
pub fn capture_file(c: &KvCapture) -> String {
    format!(
        "kv-{}-{}-{}.safetensors",
        c.source.name(),
        c.first_block,
        c.last_block
    )
}

/// What a probe is asked for, checked against the model.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeSpec {
    pub steps: usize,
    /// The thirds, then the `--stages` ranges.
    pub stages: Vec<Stage>,
    /// `--intervene` arguments as given (united into one intervened call).
    pub intervene: Vec<String>,
    pub interventions: Vec<Intervention>,
    /// `--capture`: the baseline call also returns these K/V.
    pub capture: Option<KvCapture>,
    /// `--inject FILE`: the file name and its K/V, read by a third call.
    pub inject: Option<(String, std::sync::Arc<KvData>)>,
}

impl ProbeSpec {
    /// Parse and check `--steps`, `--stages` and `--intervene` for a model
    /// with config `cfg`; errors name the argument.
    pub fn new(
        cfg: &Config,
        steps: usize,
        stages: Option<&str>,
        intervene: &[String],
    ) -> Result<ProbeSpec> {
        if steps == 0 {
            return Err(Error::arg("probe", "--steps", "must be >= 1"));
        }
        let mut st = thirds(cfg.layers);
        if let Some(s) = stages {
            st.extend(parse_stages(s, cfg.layers)?);
        }
        let interventions = intervene
            .iter()
            .map(|s| Intervention::parse(s, cfg.layers))
            .collect::<Result<Vec<_>>>()?;
        let spec = ProbeSpec {
            steps,
            stages: st,
            intervene: intervene.to_vec(),
            interventions,
            capture: None,
            inject: None,
        };
        spec.check(cfg)?;
        Ok(spec)
    }

    /// Add `--capture` and `--inject` (already parsed and read) and check
    /// them against the model.
    pub fn with_kv(
        mut self,
        cfg: &Config,
        capture: Option<KvCapture>,
        inject: Option<(String, std::sync::Arc<KvData>)>,
    ) -> Result<ProbeSpec> {
        self.capture = capture;
        self.inject = inject;
        self.check(cfg)?;
        Ok(self)
    }

    fn check(&self, cfg: &Config) -> Result<()> {
        self.baseline_call().validate(cfg)?;
        if let Some(c) = self.intervened_call() {
            c.validate(cfg)?;
        }
        if let Some(c) = self.injected_call() {
            c.validate(cfg)?;
        }
        Ok(())
    }

    /// The names of every file in the output folder a probe of this spec
    /// writes or removes (the stale intervened/injected files go too), for
    /// checking the folder before the calls run (`crate::files::outfile`).
    pub fn file_names(&self) -> Vec<String> {
        let mut names: Vec<String> = ["allocation.csv", "allocation.json", "routing.png"]
            .into_iter()
            .chain(INTERVENED_FILES)
            .chain(INJECTED_FILES)
            .chain(["handoff.png"])
            .chain(queries::FILES)
            .map(String::from)
            .collect();
        names.extend(self.capture.as_ref().map(capture_file));
        names
    }

    pub fn baseline_call(&self) -> CallOptions {
        CallOptions {
            steps: self.steps,
            telemetry: true,
            capture: self.capture,
            ..Default::default()
        }
    }

    /// The call whose action queries read `--inject`'s K/V, if given.
    pub fn injected_call(&self) -> Option<CallOptions> {
        self.inject.as_ref().map(|(_, kv)| CallOptions {
            steps: self.steps,
            telemetry: true,
            inject: Some(kv.clone()),
            ..Default::default()
        })
    }

    /// The intervened call, if any `--intervene` was given.
    pub fn intervened_call(&self) -> Option<CallOptions> {
        (!self.interventions.is_empty()).then(|| CallOptions {
            interventions: self.interventions.clone(),
            capture: None,
            ..self.baseline_call()
        })
    }

    /// What a non-baseline run changed, for titles and reports.
    pub fn describe(&self, label: &str) -> String {
        match label {
            "intervened" => format!("intervened: {}", self.intervene.join(" ")),
            "injected" => match &self.inject {
                Some((f, kv)) => format!(
                    "injected: {} K/V of blocks {}-{} from {f}",
                    kv.capture.source.name(),
                    kv.capture.first_block,
                    kv.capture.last_block
                ),
                None => "injected".into(),
            },
            other => other.to_string(),
        }
    }
}

/// Where the probed call came from (recorded in the JSON files).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct Provenance {
    pub weights: String,
    pub inputs: String,
    pub seed: u64,
}

/// One call of a probe and its analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// `baseline`, `intervened` or `injected`.
    pub label: &'static str,
    pub outputs: Outputs,
    pub routing: Routing,
}

/// Change of one sample's action chunk between the baseline and another call.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ActionChange {
    pub sample: usize,
    /// `||a_base||_2` over the sample's `[chunk, action_dim]` chunk.
    pub baseline_norm: f64,
    /// `||a_other||_2`.
    pub other_norm: f64,
    /// `||a_other - a_base||_2`.
    pub l2: f64,
    /// `l2 / baseline_norm` (0 when the baseline chunk is all zeros).
    pub relative: f64,
}

/// Per-sample L2 change of the action chunks (`chunk_len` values a sample).
pub fn action_change(base: &[f32], other: &[f32], chunk_len: usize) -> Vec<ActionChange> {
    base.chunks_exact(chunk_len)
        .zip(other.chunks_exact(chunk_len))
        .enumerate()
        .map(|(sample, (a, b))| {
            let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>().sqrt();
            let baseline_norm = norm(&mut a.iter().map(|&x| x as f64));
            let other_norm = norm(&mut b.iter().map(|&x| x as f64));
            let l2 = norm(&mut a.iter().zip(b).map(|(&x, &y)| y as f64 - x as f64));
            ActionChange {
                sample,
                baseline_norm,
                other_norm,
                l2,
                relative: if baseline_norm > 0.0 {
                    l2 / baseline_norm
                } else {
                    0.0
                },
            }
        })
        .collect()
}

/// A finished probe: the baseline, the intervened call if asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct Probe {
    pub spec: ProbeSpec,
    pub provenance: Provenance,
    pub layers: usize,
    /// `chunk * action_dim`: values of one sample's action chunk.
    pub chunk_len: usize,
    pub chunk_shape: [usize; 2],
    /// Token counts per sample before interventions (see [`key_counts`]).
    pub keys: Vec<[usize; 5]>,
    pub baseline: Run,
    pub intervened: Option<Run>,
    pub injected: Option<Run>,
    /// The baseline's K/V when `--capture` asked for them, and the config to
    /// stamp the capture file with.
    pub captured: Option<(KvData, Config)>,
    /// The baseline's routing of every query stream.
    pub queries: QueryStreams,
}

/// Run a probe on `engine`: the baseline call, then the intervened call.
pub fn run(
    engine: &Engine,
    inputs: &Inputs,
    spec: ProbeSpec,
    provenance: Provenance,
) -> Result<Probe> {
    let mut base = engine.run(inputs, &spec.baseline_call())?;
    let captured = base.captured.take();
    let other = match spec.intervened_call() {
        Some(call) => Some(engine.run(inputs, &call)?),
        None => None,
    };
    let injected = match spec.injected_call() {
        Some(call) => Some(engine.run(inputs, &call)?),
        None => None,
    };
    let mut p = from_outputs(engine.config(), inputs, spec, provenance, base, other)?;
    p.with_injected(engine.config(), injected)?;
    p.captured = captured.map(|k| (k, engine.config().clone()));
    Ok(p)
}

/// Build a probe from calls already made (with telemetry).
pub fn from_outputs(
    cfg: &Config,
    inputs: &Inputs,
    spec: ProbeSpec,
    provenance: Provenance,
    baseline: Outputs,
    intervened: Option<Outputs>,
) -> Result<Probe> {
    let keys = key_counts(cfg, inputs);
    let make = |label: &'static str, out: Outputs, iv: &[Intervention]| -> Result<Run> {
        let alloc = out.allocation.clone().ok_or_else(|| {
            Error::Internal(format!("the {label} call returned no attention allocation"))
        })?;
        if out.steps != spec.steps {
            return Err(Error::Internal(format!(
                "the {label} call ran {} steps, the probe asked for {}",
                out.steps, spec.steps
            )));
        }
        let routing = Routing::new(alloc, spec.steps, cfg.layers, keys.clone(), iv)?;
        Ok(Run {
            label,
            outputs: out,
            routing,
        })
    };
    let queries = QueryStreams::new(cfg, &baseline, &keys)?;
    let baseline = make("baseline", baseline, &[])?;
    let intervened = match intervened {
        Some(o) => Some(make("intervened", o, &spec.interventions)?),
        None => None,
    };
    Ok(Probe {
        injected: None,
        captured: None,
        queries,
        layers: cfg.layers,
        chunk_len: cfg.chunk_len(),
        chunk_shape: [cfg.action.chunk, cfg.action.action_dim],
        keys,
        spec,
        provenance,
        baseline,
        intervened,
    })
}

// ---- files ----

/// `allocation.csv`: one row per sample, step, block and source.
///
/// Columns: `sample,step,block,source,keys,total_keys,hidden,R,E` where
/// `keys` is |K_m| (the keys of that source the sample's action queries can
/// see in that block: 0 if hidden), `total_keys` is |K| (their sum over the
/// five sources), `hidden` is 1 where an intervention hides the source, R is
/// the allocation exactly as the call returned it (shortest f32 text that
/// reads back to the same f32), and E is empty where it is undefined
/// (|K_m| = 0).
pub fn csv(r: &Routing) -> String {
    let mut s = String::from("sample,step,block,source,keys,total_keys,hidden,R,E\n");
    for b in 0..r.batch {
        for j in 0..r.steps {
            for l in 0..r.layers {
                for c in r.cells(b, j, l) {
                    s.push_str(&format!(
                        "{b},{j},{l},{},{},{},{},{},{}\n",
                        c.source, c.keys, c.total, c.hidden as u8, c.r, c.e
                    ));
                }
            }
        }
    }
    s
}

#[derive(Serialize)]
struct CrossoverJson {
    block: usize,
    persistence: f64,
}

impl From<Crossover> for CrossoverJson {
    fn from(c: Crossover) -> Self {
        CrossoverJson {
            block: c.block,
            persistence: c.persistence,
        }
    }
}

#[derive(Serialize)]
struct HandoffJson {
    /// Per block: future minus vl_image allocation (fractions).
    future_minus_image: Vec<f64>,
    crossover: Option<CrossoverJson>,
    /// The same criterion on future minus vl_image enrichment.
    enrichment_crossover: Option<CrossoverJson>,
}

#[derive(Serialize)]
struct StabilityJson {
    definition: &'static str,
    mean_pearson: Option<f64>,
    min_pearson: Option<f64>,
    per_sample: Vec<Option<f64>>,
    pairs_per_sample: usize,
}

impl From<Stability> for StabilityJson {
    fn from(s: Stability) -> Self {
        StabilityJson {
            definition: "per sample, Pearson r between the flattened [layers x 5] allocation profiles of every pair of steps, averaged over pairs; then averaged over samples",
            mean_pearson: s.mean,
            min_pearson: s.min,
            per_sample: s.per_sample,
            pairs_per_sample: s.pairs,
        }
    }
}

#[derive(Serialize)]
struct AllocationJson<'a> {
    run: &'static str,
    provenance: &'a Provenance,
    batch: usize,
    steps: usize,
    layers: usize,
    sources: [&'static str; 5],
    interventions: Vec<String>,
    /// Per block: the sources hidden from action queries.
    hidden: Vec<Vec<&'static str>>,
    /// Per sample: keys of each source before interventions.
    keys: Vec<[usize; 5]>,
    /// `[B][steps][layers][5]` as the call returned it.
    allocation: Vec<Vec<Vec<[f32; 5]>>>,
    /// `[B][steps][layers][5]`, null where undefined.
    enrichment: Vec<Vec<Vec<[Option<f64>; 5]>>>,
    /// `[layers][5]`: per sample mean over steps, then mean over samples.
    blocks: Vec<[f64; 5]>,
    stages: Vec<StageJson>,
    handoff: HandoffJson,
    stability: StabilityJson,
    #[serde(skip_serializing_if = "Option::is_none")]
    action_change: Option<Vec<ActionChange>>,
}

impl Probe {
    /// Add the injected call's outputs (with telemetry).
    pub fn with_injected(&mut self, cfg: &Config, out: Option<Outputs>) -> Result<()> {
        let Some(out) = out else { return Ok(()) };
        let alloc = out.allocation.clone().ok_or_else(|| {
            Error::Internal("the injected call returned no attention allocation".into())
        })?;
        let routing = Routing::new(alloc, self.spec.steps, cfg.layers, self.keys.clone(), &[])?;
        self.injected = Some(Run {
            label: "injected",
            outputs: out,
            routing,
        });
        Ok(())
    }

    fn json(&self, run: &Run) -> Result<Vec<u8>> {
        let r = &run.routing;
        let interventions = if run.label == "intervened" {
            self.spec.intervene.clone()
        } else {
            Vec::new()
        };
        let mut allocation = Vec::with_capacity(r.batch);
        let mut enrichment = Vec::with_capacity(r.batch);
        for b in 0..r.batch {
            let mut a_steps = Vec::with_capacity(r.steps);
            let mut e_steps = Vec::with_capacity(r.steps);
            for j in 0..r.steps {
                let mut a_blocks = Vec::with_capacity(r.layers);
                let mut e_blocks = Vec::with_capacity(r.layers);
                for l in 0..r.layers {
                    let o = ((b * r.steps + j) * r.layers + l) * 5;
                    let mut a = [0f32; 5];
                    a.copy_from_slice(&r.allocation[o..o + 5]);
                    a_blocks.push(a);
                    let e = r.enrichment(b, j, l);
                    e_blocks.push([e[3], e[4], e[5], e[6], e[7]]);
                }
                a_steps.push(a_blocks);
                e_steps.push(e_blocks);
            }
            allocation.push(a_steps);
            enrichment.push(e_steps);
        }
        let stages = self
            .spec
            .stages
            .iter()
            .map(|st| StageJson::of(r, st))
            .collect();
        let j = AllocationJson {
            run: run.label,
            provenance: &self.provenance,
            batch: r.batch,
            steps: r.steps,
            layers: r.layers,
            sources: Source::ALL.map(|s| s.name()),
            interventions,
            hidden: r
                .hidden
                .iter()
                .map(|h| {
                    Source::ALL
                        .iter()
                        .filter(|s| h[s.index()])
                        .map(|s| s.name())
                        .collect()
                })
                .collect(),
            keys: r.keys.clone(),
            allocation,
            enrichment,
            blocks: r.blocks(),
            stages,
            handoff: HandoffJson {
                future_minus_image: r.handoff(),
                crossover: r.crossover().map(Into::into),
                enrichment_crossover: r.enrichment_crossover().map(Into::into),
            },
            stability: r.stability().into(),
            action_change: (run.label != "baseline").then(|| self.action_changes(run)),
        };
        let mut v = serde_json::to_vec_pretty(&j)
            .map_err(|e| Error::Internal(format!("allocation JSON: {e}")))?;
        v.push(b'\n');
        Ok(v)
    }

    fn action_changes(&self, run: &Run) -> Vec<ActionChange> {
        action_change(
            &self.baseline.outputs.action,
            &run.outputs.action,
            self.chunk_len,
        )
    }

    fn subtitle(&self, run: &Run) -> String {
        let b = run.routing.batch;
        let mut s = format!(
            "mean over {} step{} and {b} sample{}",
            self.spec.steps,
            if self.spec.steps == 1 { "" } else { "s" },
            if b == 1 { "" } else { "s" },
        );
        if run.label != "baseline" {
            s.push_str(&format!(", {}", self.spec.describe(run.label)));
        }
        s
    }

    /// Every file of the probe, rendered in memory: `(name, bytes)`.
    pub fn files(&self) -> Result<Vec<(String, Vec<u8>)>> {
        let mut files = Vec::new();
        let runs: Vec<&Run> = std::iter::once(&self.baseline)
            .chain(self.intervened.as_ref())
            .chain(self.injected.as_ref())
            .collect();
        for run in &runs {
            let suffix = if run.label == "baseline" {
                String::new()
            } else {
                format!("-{}", run.label)
            };
            files.push((
                format!("allocation{suffix}.csv"),
                csv(&run.routing).into_bytes(),
            ));
            files.push((format!("allocation{suffix}.json"), self.json(run)?));
            files.push((
                format!("routing{suffix}.png"),
                plot::routing_png(
                    &run.routing.blocks(),
                    &run.routing.hidden,
                    &format!("Action-query attention allocation by block ({})", run.label),
                    &self.subtitle(run),
                )?,
            ));
        }
        let curves: Vec<plot::Curve> = runs
            .iter()
            .map(|run| plot::Curve {
                label: if run.label == "baseline" {
                    "baseline".to_string()
                } else {
                    self.spec.describe(run.label)
                },
                diff: run.routing.handoff(),
                crossover: run.routing.crossover(),
            })
            .collect();
        files.extend(
            self.queries
                .files(&self.spec.stages, &self.subtitle(&self.baseline))?,
        );
        files.push((
            "handoff.png".into(),
            plot::handoff_png(
                &curves,
                &thirds(self.layers),
                &format!(
                    "Visual handoff: future minus VL-image attention of the action queries ({})",
                    self.subtitle(&self.baseline)
                ),
            )?,
        ));
        Ok(files)
    }

    /// Render everything, then create `dir` and write the files atomically.
    /// Returns the paths written.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let files = self.files()?;
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let mut written = Vec::new();
        for (name, bytes) in files {
            let p = dir.join(&name);
            crate::files::stfile::write_atomic(&p, &bytes)?;
            written.push(p);
        }
        if let Some((kv, cfg)) = &self.captured {
            let p = dir.join(capture_file(&kv.capture));
            kv.write(&p, cfg)?;
            written.push(p);
        }
        for (present, names) in [
            (self.intervened.is_some(), INTERVENED_FILES),
            (self.injected.is_some(), INJECTED_FILES),
        ] {
            if present {
                continue;
            }
            for name in names {
                let p = dir.join(name);
                if p.is_file() {
                    std::fs::remove_file(&p).map_err(|source| Error::Io { path: p, source })?;
                }
            }
        }
        Ok(written)
    }

    // ---- the printed report ----

    fn stage_rows(&self, r: &Routing) -> Vec<(String, [Option<f64>; 8])> {
        self.spec
            .stages
            .iter()
            .map(|st| (st.name.clone(), r.stage_allocation(st).map(Some)))
            .collect()
    }

    fn enrichment_rows(&self, r: &Routing) -> Vec<(String, [Option<f64>; 8])> {
        self.spec
            .stages
            .iter()
            .map(|st| (st.name.clone(), r.stage_enrichment(st)))
            .collect()
    }

    fn routing_report(&self, run: &Run) -> String {
        let r = &run.routing;
        let mut s = String::new();
        s.push_str(&format!(
            "attention allocation of the action queries, {} (% of their attention; each sample averaged over steps, then samples with equal weight; a stage is the mean over its blocks):\n",
            run.label
        ));
        s.push_str(&table(&self.stage_rows(r), Cells::Percent));
        s.push('\n');
        for st in &self.spec.stages {
            let a = r.stage_allocation(st);
            let e = r.stage_enrichment(st);
            let pe = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
            s.push_str(&format!(
                "  {}: VL {:.1}%, video {:.1}% and action {:.1}% of action attention; VL-image {:.1}% (E {}), future {:.1}% (E {})\n",
                st.name,
                100.0 * a[0],
                100.0 * a[1],
                100.0 * a[2],
                100.0 * a[4],
                pe(e[4]),
                100.0 * a[6],
                pe(e[6]),
            ));
        }
        s.push_str(
            "\nenrichment E = R / (|K_m| / |K|) over the keys the action queries can see (1 = a uniform spread over them):\n",
        );
        s.push_str(&table(&self.enrichment_rows(r), Cells::Ratio));
        let cross = |c: Option<Crossover>| match c {
            Some(c) => format!(
                "block {} (future > image in {:.0}% of blocks {}-{})",
                c.block,
                100.0 * c.persistence,
                c.block,
                self.layers - 1
            ),
            None => "none".to_string(),
        };
        s.push_str(&format!(
            "\nhandoff (future minus VL-image, first block of 3 consecutive blocks above 0): raw {}; token-normalised {}\n",
            cross(r.crossover()),
            cross(r.enrichment_crossover())
        ));
        let st = r.stability();
        s.push_str(&match st.mean {
            Some(m) => format!(
                "stability across steps: mean pairwise Pearson r {m:.4} ({} step pairs per sample, min {:.4})\n",
                st.pairs,
                st.min.unwrap_or(m)
            ),
            None if r.steps < 2 => "stability across steps: undefined with one step\n".into(),
            None => "stability across steps: undefined (constant profiles)\n".into(),
        });
        s
    }

    /// Action change, routing and allocation change of a non-baseline run.
    fn variant_report(&self, run: &Run) -> String {
        let mut s = format!(
            "action chunk change (L2 over each sample's [{}, {}] chunk):\n",
            self.chunk_shape[0], self.chunk_shape[1]
        );
        s.push_str(&format!(
            "{:<8} {:>12} {:>12} {:>12} {:>9}\n",
            "sample",
            "|baseline|",
            format!("|{}|", run.label),
            "L2 change",
            "relative"
        ));
        for c in self.action_changes(run) {
            s.push_str(&format!(
                "{:<8} {:>12.4} {:>12.4} {:>12.4} {:>8.1}%\n",
                c.sample,
                c.baseline_norm,
                c.other_norm,
                c.l2,
                100.0 * c.relative
            ));
        }
        s.push('\n');
        s.push_str(&self.routing_report(run));
        s.push_str(&format!(
            "\nchange of allocation, {} minus baseline (percentage points):\n",
            run.label
        ));
        let base = self.stage_rows(&self.baseline.routing);
        let rows: Vec<(String, [Option<f64>; 8])> = self
            .stage_rows(&run.routing)
            .into_iter()
            .zip(base)
            .map(|((n, a), (_, b))| {
                let mut d = [None; 8];
                for c in 0..8 {
                    d[c] = Some(a[c].unwrap_or(0.0) - b[c].unwrap_or(0.0));
                }
                (n, d)
            })
            .collect();
        s.push_str(&table(&rows, Cells::Points));
        s
    }

    /// The report `ewam probe` prints.
    pub fn report(&self) -> String {
        let mut s = format!(
            "ewam probe: {} blocks, {} flow step{}, {} sample{}\n",
            self.layers,
            self.spec.steps,
            if self.spec.steps == 1 { "" } else { "s" },
            self.keys.len(),
            if self.keys.len() == 1 { "" } else { "s" },
        );
        s.push_str("keys an action query can see (before interventions):\n");
        for (b, k) in self.keys.iter().enumerate() {
            s.push_str(&format!(
                "  sample {b}: vl_text {}, vl_image {}, condition {}, future {}, action {} (|K| = {})\n",
                k[0],
                k[1],
                k[2],
                k[3],
                k[4],
                k.iter().sum::<usize>()
            ));
        }
        s.push('\n');
        s.push_str(&self.routing_report(&self.baseline));
        s.push('\n');
        s.push_str(&self.queries.report(&self.spec.stages));
        if let Some(iv) = &self.intervened {
            s.push_str(&format!(
                "\n---- intervention: {} (hidden from the action queries only; |K| of those blocks counts only the visible keys) ----\n",
                self.spec.intervene.join(" ")
            ));
            s.push_str(&self.variant_report(iv));
        }
        if let Some(ij) = &self.injected {
            s.push_str(&format!(
                "\n---- {} (read by the action queries only; other queries see the live K/V) ----\n",
                self.spec.describe("injected")
            ));
            s.push_str(&self.variant_report(ij));
        }
        s
    }
}
