//! The plan report: what a plan launches and how each GEMM is tiled, from
//! its dispatch lists, for `ewam plan` (any adapter profile, no GPU) and
//! `ewam bench --json` (the adapter it ran on).
//!
//! Per GEMM shape class (M, N, K and the kernel configuration) it gives
//! the launches per step (or per call), the kernel and its tile, and the
//! FLOPs and global-memory bytes of one launch at that tile (a model of the
//! tile, [`ewam_kernels::TileInfo`], not a measurement). With an adapter
//! profile's nominal peaks it adds a roofline: each class at
//! `max(FLOPs / peak, compulsory bytes / bandwidth)` (the tile's re-reads
//! come mostly from the L2 cache, whose bandwidth no vendor publishes).

use std::collections::BTreeMap;

use ewam_kernels::profiles::AdapterProfile;
use ewam_kernels::{Dispatch, Family, Gpu};
use serde::Serialize;

use super::plan::Plan;
use crate::context::Context;

/// One GEMM shape class of a dispatch list.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct GemmClass {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    /// Launches of this class per step (or per call, in `gemm_classes_once`).
    pub count: usize,
    pub kernel: String,
    pub config: String,
    pub matrix_units: bool,
    /// `[bm, bn, bk]` of one workgroup.
    pub wg_tile: [u32; 3],
    /// Subgroup slots per workgroup (0 for SIMT kernels).
    pub subgroups: u32,
    /// Accumulators per subgroup (matrix units) or per thread (SIMT).
    pub accumulators: u32,
    pub split_k: u32,
    /// Workgroups of one launch (its main pass).
    pub workgroups: u64,
    /// FLOPs of one launch, the global-memory bytes its tile moves (every
    /// re-read, mostly from L2) and the compulsory bytes (each operand
    /// once: what DRAM must move).
    pub flops: u64,
    pub global_bytes: u64,
    pub dram_bytes: u64,
    /// `max(flops / peak, dram_bytes / bandwidth)` of one launch at the
    /// profile's nominal peaks (the tensor peak on the matrix units, the f32
    /// SIMT peak otherwise; microseconds), when known.
    pub roofline_us: Option<f64>,
}

/// The attention launches of a list, by kernel configuration.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AttentionClass {
    pub kernel: String,
    pub config: String,
    pub matrix_units: bool,
    pub count: usize,
}

/// The plan block of `ewam plan --json` and `ewam bench --json`.
#[derive(Debug, Clone, Serialize)]
pub struct PlanReport {
    pub adapter: String,
    /// The simulated profile, for `ewam plan`.
    pub profile: Option<String>,
    pub precision: String,
    pub batch: usize,
    pub vl_tokens: usize,
    pub dispatches_per_step: usize,
    pub dispatches_once: usize,
    pub gemm_classes: Vec<GemmClass>,
    pub gemm_classes_once: Vec<GemmClass>,
    pub attention: Vec<AttentionClass>,
    /// Shares of the GEMM FLOPs (once and per step) and of the attention
    /// launches on the matrix units.
    pub gemm_matrix_share: f64,
    pub attention_matrix_share: f64,
    /// The sums of the step's and the once-per-call part's GEMM rooflines
    /// (ms), with a profile's peaks.
    pub gemm_roofline_ms_per_step: Option<f64>,
    pub gemm_roofline_ms_once: Option<f64>,
}

/// The GEMM classes of `list` (dispatches carrying a tile), in order of
/// first appearance.
fn gemm_classes(list: &[Dispatch], peaks: Option<(f64, f64, f64)>) -> Vec<GemmClass> {
    let mut out: Vec<GemmClass> = Vec::new();
    for d in list.iter().filter(|d| d.family == Family::Gemm) {
        let Some(t) = &d.tile else { continue };
        if let Some(c) = out
            .iter_mut()
            .find(|c| (c.m, c.n, c.k, c.config.as_str()) == (t.m, t.n, t.k, t.config.as_str()))
        {
            c.count += 1;
            continue;
        }
        let roofline_us = peaks.map(|(tensor, simt, gbs)| {
            let peak = if t.matrix_units { tensor } else { simt };
            let compute = d.flops as f64 / (peak * 1e12);
            let memory = t.dram_bytes as f64 / (gbs * 1e9);
            compute.max(memory) * 1e6
        });
        out.push(GemmClass {
            m: t.m,
            n: t.n,
            k: t.k,
            count: 1,
            kernel: t.kernel.clone(),
            config: t.config.clone(),
            matrix_units: t.matrix_units,
            wg_tile: t.wg_tile,
            subgroups: t.subgroups,
            accumulators: t.accumulators,
            split_k: t.split_k,
            workgroups: d.workgroups.iter().map(|&w| w as u64).product(),
            flops: d.flops,
            global_bytes: t.global_bytes,
            dram_bytes: t.dram_bytes,
            roofline_us,
        });
    }
    out
}

fn attention_classes(list: &[Dispatch]) -> Vec<AttentionClass> {
    let mut out: BTreeMap<String, AttentionClass> = BTreeMap::new();
    for d in list.iter().filter(|d| d.family == Family::Attention) {
        let (kernel, config) = match &d.tile {
            Some(t) => (t.kernel.clone(), t.config.clone()),
            None => (d.variant.to_string(), d.variant.to_string()),
        };
        out.entry(format!("{kernel} {config}"))
            .or_insert(AttentionClass {
                kernel,
                config,
                matrix_units: d.matrix_units,
                count: 0,
            })
            .count += 1;
    }
    out.into_values().collect()
}

impl PlanReport {
    /// The report of `plan` built on `ctx` (with `profile`'s peaks for the
    /// roofline, when given).
    pub fn of(plan: &Plan, ctx: &Context, profile: Option<&AdapterProfile>) -> PlanReport {
        let (once, step) = plan.dispatch_lists();
        let (d_once, d_step, _) = plan.dispatch_counts();
        let peaks = profile
            .filter(|p| p.peak_tflops > 0.0 && p.bandwidth_gbs > 0.0)
            .map(|p| (p.peak_tflops, p.peak_f32_tflops, p.bandwidth_gbs));
        let per_step = gemm_classes(step, peaks);
        let per_call = gemm_classes(once, peaks);
        let roofline = |classes: &[GemmClass]| {
            peaks.map(|_| {
                classes
                    .iter()
                    .map(|c| c.count as f64 * c.roofline_us.unwrap_or(0.0))
                    .sum::<f64>()
                    / 1e3
            })
        };
        let (gemm_roofline_ms_per_step, gemm_roofline_ms_once) =
            (roofline(&per_step), roofline(&per_call));
        let (_, gemm_matrix_share, attention_matrix_share) = variants(&[once, step]);
        PlanReport {
            adapter: ctx.adapter_info().name.clone(),
            profile: profile.map(|p| p.name.to_string()),
            precision: ctx.precision().name().into(),
            batch: plan.shape.batch,
            vl_tokens: plan.shape.vl_tokens,
            dispatches_per_step: d_step,
            dispatches_once: d_once,
            gemm_classes_once: per_call,
            gemm_classes: per_step,
            attention: attention_classes(step),
            gemm_matrix_share,
            attention_matrix_share,
            gemm_roofline_ms_per_step,
            gemm_roofline_ms_once,
        }
    }

    /// The report as text.
    pub fn render(&self) -> String {
        let mut s = format!(
            "plan on {}{} at {}, batch {}, {} VL tokens: {} dispatches per step, {} once per call\n",
            self.adapter,
            self.profile
                .as_ref()
                .map_or(String::new(), |p| format!(" (profile {p})")),
            self.precision,
            self.batch,
            self.vl_tokens,
            self.dispatches_per_step,
            self.dispatches_once,
        );
        s.push_str(&format!(
            "on the matrix units: {:.1}% of GEMM FLOPs, {:.1}% of attention launches\n",
            100.0 * self.gemm_matrix_share,
            100.0 * self.attention_matrix_share
        ));
        for (title, classes) in [
            ("GEMM classes per step", &self.gemm_classes),
            ("GEMM classes once per call", &self.gemm_classes_once),
        ] {
            s.push_str(&format!(
                "{title}:\n  {:>5} {:>6} {:>6} {:>5}  {:<12} {:<34} {:>13} {:>4} {:>4} {:>3} {:>7} {:>9} {:>10}{}\n",
                "m", "n", "k", "count", "kernel", "config", "tile", "sg", "acc", "sk", "wgs", "GFLOP", "MB",
                if self.gemm_roofline_ms_per_step.is_some() { "  roofline us" } else { "" }
            ));
            for c in classes.iter() {
                s.push_str(&format!(
                    "  {:>5} {:>6} {:>6} {:>5}  {:<12} {:<34} {:>13} {:>4} {:>4} {:>3} {:>7} {:>9.3} {:>10.2}{}\n",
                    c.m,
                    c.n,
                    c.k,
                    c.count,
                    c.kernel,
                    c.config,
                    format!("{}x{}x{}", c.wg_tile[0], c.wg_tile[1], c.wg_tile[2]),
                    c.subgroups,
                    c.accumulators,
                    c.split_k,
                    c.workgroups,
                    c.flops as f64 / 1e9,
                    c.global_bytes as f64 / 1e6,
                    c.roofline_us.map_or(String::new(), |r| format!("  {r:>11.1}")),
                ));
            }
        }
        s.push_str("attention launches per step:\n");
        for a in &self.attention {
            s.push_str(&format!(
                "  {:>5} x {:<16} {}{}\n",
                a.count,
                a.kernel,
                a.config,
                if a.matrix_units {
                    " (matrix units)"
                } else {
                    ""
                }
            ));
        }
        if let (Some(r), Some(o)) = (self.gemm_roofline_ms_per_step, self.gemm_roofline_ms_once) {
            s.push_str(&format!(
                "GEMM roofline at the profile's nominal peaks: {r:.2} ms per step, {o:.2} ms once per call\n"
            ));
        }
        s
    }
}

/// The variants of each family in `lists` and the matrix units' shares
/// (GEMM by FLOPs, attention by launches: their FLOPs depend on the call).
pub fn variants(lists: &[&[ewam_kernels::Dispatch]]) -> (BTreeMap<String, Vec<String>>, f64, f64) {
    let mut v: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let (mut gemm, mut gemm_mu, mut att, mut att_mu) = (0u64, 0u64, 0usize, 0usize);
    for d in lists.iter().flat_map(|l| l.iter()) {
        let e = v.entry(d.family.name().to_string()).or_default();
        if !e.iter().any(|x| x == d.variant) {
            e.push(d.variant.to_string());
        }
        match d.family {
            Family::Gemm => {
                gemm += d.flops;
                gemm_mu += if d.matrix_units { d.flops } else { 0 };
            }
            Family::Attention => {
                att += 1;
                att_mu += usize::from(d.matrix_units);
            }
            _ => {}
        }
    }
    let share = |a: f64, b: f64| if b > 0.0 { a / b } else { 0.0 };
    (
        v,
        share(gemm_mu as f64, gemm as f64),
        share(att_mu as f64, att as f64),
    )
}
