//! Fused masked trimodal attention: segmented, block-skipping flash attention
//! with per-source telemetry, interventions and K/V injection.
//!
//! Math (SPEC sections 3, 4 "Joint attention", 8): per head,
//! `O = softmax(Q K^T / sqrt(head_dim)) V` over the keys a query may see.
//! Queries and keys come in *segments*: rows of one stream of one sample,
//! living in one of five buffers (*inputs*: fresh fused q/k/v buffers, K/V
//! caches, injected K/V). A query segment lists the key segments it sees
//! ([`Visibility`], the caller's table over its stream names). The host splits query segments
//! into tiles of [`BQ`] rows and key segments into tiles of at most [`BK`]
//! rows ([`TileList`]); each workgroup runs one (query tile, head) over its
//! key tiles only, so a hidden (query tile, key tile) pair is never loaded.
//!
//! Telemetry: for query segments flagged `telemetry`, the kernel also returns
//! the softmax mass on each key source ([`SourceId`], at most
//! [`MAX_SOURCES`] per call, named by the caller), summed over the tile's
//! rows, per (tile, head); [`TileList::reduce_telemetry`] sums tiles per
//! segment.
//!
//! Interventions act on steered query tiles only ([`Visibility::steered`]):
//! a hide mask (bit per source) drops those key tiles; injected sources read
//! their K/V from input 4 (`[rows, 2, heads*head_dim]` per step) instead of
//! the live buffers.
//!
//! The module is split by role: `tiles` (streams, visibility, segments,
//! the tile sizes and the tile lists the host builds), `launch` (the
//! parameter block and the GPU launcher), `cpu` (the plain reference and the
//! tolerances against it) and `tune` (the autotuner's side). This file only
//! declares and re-exports, so `ewam_kernels::attention::X` names every
//! public item and no child imports it (no import cycle through it).

mod cpu;
mod launch;
mod tiles;
mod tune;

pub use cpu::{attention_cpu, COOP_TOLERANCE, TOLERANCE};
pub use launch::{
    attention_flops, attention_gpu, attention_params, auto_strategy, candidates, coop_heuristic,
    AttentionArgs, AttentionShape, AttentionStrategy, AttnCoop, Inject, Params, TelemetryOut,
};
pub use tiles::{
    joint_segments, KeySeg, QuerySeg, SourceId, Stream, TileList, Visibility, BK, BQ, KT,
    MAX_SOURCES, QT,
};

pub(crate) use launch::PARAMS_SIZE;
pub use tune::PROBE_ROWS;
