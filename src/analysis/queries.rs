//! The routing of every query stream (SPEC section 8,
//! `attention.allocation_queries [B, steps, layers, 4, 5]`): for the
//! condition, future, action and VL queries, the allocation on each key
//! source with the keys that stream can see, so that the enrichment of each
//! is over its own visible keys. Under the asymmetric mask the VL queries
//! see VL keys only (and, in `isolated` mode, the condition queries the
//! condition only); under the bidirectional mask (the paper's ablation,
//! "Attention Routing under a Fully Bidirectional Mask") every stream sees
//! every source, and the VL queries' allocation is the figure's panel (b).
//!
//! `ewam probe` writes `queries.csv`, `queries.json` and
//! `routing-queries.png` (the VL queries' heatmap beside the action
//! queries') from [`QueryStreams`], and prints [`QueryStreams::report`].
//! Interventions and injection act on the action queries only, so these
//! are the baseline call's.

use serde::Serialize;

use crate::analysis::plot;
use crate::analysis::routing::{table, Cells, Routing, Stage, StageJson};
use crate::models::ewam::call::{Outputs, Source};
pub use crate::models::ewam::visibility::rows_of;
use crate::models::ewam::visibility::{visible, Mask, Query};
use crate::models::ewam::Config;
use crate::{Error, Result};

/// The files [`QueryStreams::files`] writes.
pub const FILES: [&str; 3] = ["queries.csv", "queries.json", "routing-queries.png"];

/// One query stream's routing.
#[derive(Debug, Clone, PartialEq)]
pub struct Stream {
    pub query: Query,
    /// Its allocation `[B, steps, layers, 5]`, the keys it sees (per
    /// sample, [`stream_keys`]) and no hidden source.
    pub routing: Routing,
}

/// Every query stream's routing of one call, in SPEC order (condition,
/// future, action, VL).
#[derive(Debug, Clone, PartialEq)]
pub struct QueryStreams {
    pub mask: Mask,
    pub streams: Vec<Stream>,
}

/// The keys of each source that the `query` rows of each sample can see
/// (`keys`: what the action queries see, [`crate::analysis::routing::key_counts`]):
/// 0 for the sources the visibility table hides from them.
pub fn stream_keys(keys: &[[usize; 5]], query: Query, mask: Mask) -> Vec<[usize; 5]> {
    keys.iter()
        .map(|k| {
            let mut v = *k;
            for s in Source::ALL {
                if !visible(query, s, mask) {
                    v[s.index()] = 0;
                }
            }
            v
        })
        .collect()
}

impl QueryStreams {
    /// From a call's outputs (with telemetry) on a model with config `cfg`;
    /// `keys` are the action queries' keys per sample.
    pub fn new(cfg: &Config, out: &Outputs, keys: &[[usize; 5]]) -> Result<QueryStreams> {
        let all = out.allocation_queries.as_ref().ok_or_else(|| {
            Error::Internal("the call returned no allocation of its query streams".into())
        })?;
        let mask = Mask::of(cfg);
        let streams = Query::TELEMETRY
            .into_iter()
            .map(|query| {
                let routing = Routing::new(
                    rows_of(all, query),
                    out.steps,
                    cfg.layers,
                    stream_keys(keys, query, mask),
                    &[],
                )?;
                Ok(Stream { query, routing })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(QueryStreams { mask, streams })
    }

    /// The routing of one stream.
    pub fn of(&self, query: Query) -> &Routing {
        let s = self.streams.iter().find(|s| s.query == query);
        &s.expect("every query stream is present").routing
    }

    /// `queries.csv`: `sample,step,block,query,source,keys,total_keys,R,E`,
    /// one row per sample, step, block, query stream and source; `keys` is
    /// |K_m| as that stream sees it, R exactly as the call returned it, E
    /// empty where undefined.
    pub fn csv(&self) -> String {
        let mut s = String::from("sample,step,block,query,source,keys,total_keys,R,E\n");
        let Some(first) = self.streams.first() else {
            return s;
        };
        let r0 = &first.routing;
        for b in 0..r0.batch {
            for j in 0..r0.steps {
                for l in 0..r0.layers {
                    for st in &self.streams {
                        for c in st.routing.cells(b, j, l) {
                            s.push_str(&format!(
                                "{b},{j},{l},{},{},{},{},{},{}\n",
                                st.query.name(),
                                c.source,
                                c.keys,
                                c.total,
                                c.r,
                                c.e
                            ));
                        }
                    }
                }
            }
        }
        s
    }

    /// `queries.json`: the mask, then per stream its keys, per-block
    /// allocation (`[layers][5]`, samples averaged over steps, then with
    /// equal weight) and its stage tables (allocation and enrichment).
    pub fn json(&self, stages: &[Stage]) -> Result<Vec<u8>> {
        #[derive(Serialize)]
        struct StreamJson {
            query: &'static str,
            keys: Vec<[usize; 5]>,
            blocks: Vec<[f64; 5]>,
            stages: Vec<StageJson>,
        }
        #[derive(Serialize)]
        struct Json {
            attention_mask: &'static str,
            sources: [&'static str; 5],
            streams: Vec<StreamJson>,
        }
        let streams = self
            .streams
            .iter()
            .map(|st| {
                let r = &st.routing;
                StreamJson {
                    query: st.query.name(),
                    keys: r.keys.clone(),
                    blocks: r.blocks(),
                    stages: stages.iter().map(|sg| StageJson::of(r, sg)).collect(),
                }
            })
            .collect();
        let j = Json {
            attention_mask: match self.mask {
                Mask::Bidirectional => "bidirectional",
                Mask::Isolated | Mask::Full => "asymmetric",
            },
            sources: Source::ALL.map(|s| s.name()),
            streams,
        };
        let mut v = serde_json::to_vec_pretty(&j)
            .map_err(|e| Error::Internal(format!("queries JSON: {e}")))?;
        v.push(b'\n');
        Ok(v)
    }

    /// `routing-queries.png`: the VL queries' per-block heatmap beside the
    /// action queries'.
    pub fn picture(&self, subtitle: &str) -> Result<Vec<u8>> {
        let (vl, action) = (self.of(Query::Vl).blocks(), self.of(Query::Action).blocks());
        plot::routing_pair_png(
            ("VL", &vl, "VL-query attention allocation by block"),
            (
                "action",
                &action,
                "Action-query attention allocation by block",
            ),
            subtitle,
        )
    }

    /// The three files, rendered in memory: `(name, bytes)`.
    pub fn files(&self, stages: &[Stage], subtitle: &str) -> Result<Vec<(String, Vec<u8>)>> {
        let [csv, json, png] = FILES.map(String::from);
        Ok(vec![
            (csv, self.csv().into_bytes()),
            (json, self.json(stages)?),
            (png, self.picture(subtitle)?),
        ])
    }

    /// The printed report: per stream, its stage table of allocation (and
    /// the VL queries' enrichment, the quantity the paper's ablation reads).
    pub fn report(&self, stages: &[Stage]) -> String {
        let mask = match self.mask {
            Mask::Bidirectional => "bidirectional mask: every stream sees every source",
            Mask::Isolated | Mask::Full => {
                "asymmetric mask: each stream sees the sources of SPEC section 4's table"
            }
        };
        let mut s = format!(
            "attention allocation of every query stream ({mask}; % of that stream's attention):\n"
        );
        for st in &self.streams {
            let r = &st.routing;
            let rows: Vec<(String, [Option<f64>; 8])> = stages
                .iter()
                .map(|sg| (sg.name.clone(), r.stage_allocation(sg).map(Some)))
                .collect();
            s.push_str(&format!("\n{} queries:\n", st.query.name()));
            s.push_str(&table(&rows, Cells::Percent));
        }
        let vl = self.of(Query::Vl);
        let rows: Vec<(String, [Option<f64>; 8])> = stages
            .iter()
            .map(|sg| (sg.name.clone(), vl.stage_enrichment(sg)))
            .collect();
        s.push_str("\nenrichment of the VL queries (over the keys they can see):\n");
        s.push_str(&table(&rows, Cells::Ratio));
        s
    }
}
