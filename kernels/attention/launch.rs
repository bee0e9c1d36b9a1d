//! The parameter block and the GPU launcher of the attention kernels
//! (`shaders/attention.wgsl`, `shaders/attention_subgroup.wgsl`,
//! `shaders/attention_coop8.wgsl` / `attention_coop16.wgsl`).

use super::tiles::{BQ, QT};
use crate::coop::{coop_tiles, lanes, CoopTile};
use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey, TileInfo};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};

/// Largest head_dim: must match the accumulators, `array<vec4<f32>, 8>` per
/// thread with 4 threads per row in `shaders/attention.wgsl` and four
/// 32-dim chunks per row in `shaders/attention_subgroup.wgsl`.
const MAX_HEAD_DIM: usize = 128;
/// head_dim must be a multiple: packed f16 K/V are loaded 8 halves per
/// `vec4<u32>` (`load4` in `shaders/common/attention_io.wgsl`).
const HEAD_DIM_MULTIPLE: usize = 8;
/// head_dim multiple of the subgroup kernel: 8 lanes x 4 dims per P V chunk
/// (`dc = D / 32u` in `shaders/attention_subgroup.wgsl`).
const SUBGROUP_HEAD_DIM_MULTIPLE: usize = 32;
/// Elements per `vec4` load of an f32 / packed f16 input (`load4`): input
/// offsets must be multiples.
const F32_PER_VEC4: usize = 4;
const F16_PER_VEC4: usize = 8;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Params {
    heads: u32,
    n_qtiles: u32,
    scale: f32,
    hide_mask: u32,
    inject_mask: u32,
    inject_base: u32,
    inject_step_stride: u32,
    inject_ld: u32,
    tel_base: u32,
    tel_step_stride: u32,
    input_off: [u32; 5],
    o_off: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

impl Params {
    /// The same launch with another set of sources hidden from steered queries.
    pub fn with_hide_mask(mut self, mask: u32) -> Params {
        self.hide_mask = mask;
        self
    }
}

/// Injected K/V read by steered queries for some sources.
#[derive(Debug, Clone, Copy)]
pub struct Inject {
    /// Sources read from input 4 ([`super::SourceId::bit`]s).
    pub sources: u32,
    /// Element base within input 4 of the K of row 0 (V follows K at
    /// `heads * head_dim`), elements between steps, elements per row.
    pub base: usize,
    pub step_stride: usize,
    pub ld: usize,
}

/// Telemetry output placement.
#[derive(Debug, Clone, Copy)]
pub struct TelemetryOut<'a> {
    pub buffer: &'a Tensor,
    pub base: usize,
    pub step_stride: usize,
}

/// Which kernel runs the attention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AttentionStrategy {
    /// `Coop` at f16 precision, else `Subgroup` on software adapters that
    /// have subgroups, else `Tiled` ([`auto_strategy`]).
    #[default]
    Auto,
    /// `attention.wgsl`: 64 threads, K/V tiles staged in workgroup memory.
    Tiled,
    /// `attention_subgroup.wgsl`: one 8-lane subgroup, register broadcasts
    /// (head_dim % 32 == 0).
    Subgroup,
    /// `attention_coop8.wgsl` / `attention_coop16.wgsl`: Q K^T and P V on the
    /// matrix units (cooperative matrices; Q, K, V and P rounded to f16,
    /// f32 accumulation and softmax) with this override set
    /// ([`AttnCoop`]). Needs the adapter's tile
    /// ([`crate::coop::coop_tiles`]) and head_dim % side == 0.
    Coop(AttnCoop),
}

/// One matrix-unit attention kernel: the override set of
/// `shaders/common/attention_coop.wgsl`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttnCoop {
    pub tile: CoopTile,
    /// Keys per block: 32 or 64 (two or four key tiles).
    pub kb: u32,
    /// Subgroup slots of the O tiles (1, 2 or 4).
    pub slots: u32,
    /// Shares of a steered query tile's key list (split-KV; 1 = none).
    pub kv_split: u32,
}

/// Most O tiles per slot (`MAX_OA` of the shader).
const MAX_OA: usize = 8;

impl AttnCoop {
    /// Two key tiles per block, four slots, no split.
    pub fn new(tile: CoopTile) -> AttnCoop {
        AttnCoop {
            tile,
            kb: 32,
            slots: 4,
            kv_split: 1,
        }
    }

    /// `coop16:kb64:sg4:kv2`.
    pub fn name(&self) -> String {
        format!(
            "coop{}:kb{}:sg{}:kv{}",
            self.tile.side(),
            self.kb,
            self.slots,
            self.kv_split
        )
    }

    /// The configuration of a [`AttnCoop::name`] (`coop8` / `coop16` alone:
    /// [`AttnCoop::new`]).
    pub fn parse(s: &str) -> Option<AttnCoop> {
        let mut parts = s.split(':');
        let tile = CoopTile::of_side(parts.next()?.strip_prefix("coop")?.parse().ok()?)?;
        let mut c = AttnCoop::new(tile);
        for part in parts {
            if let Some(v) = part.strip_prefix("kb") {
                c.kb = v.parse().ok()?;
            } else if let Some(v) = part.strip_prefix("sg") {
                c.slots = v.parse().ok()?;
            } else if let Some(v) = part.strip_prefix("kv") {
                c.kv_split = v.parse().ok()?;
            } else {
                return None;
            }
        }
        Some(c)
    }

    /// Bytes of workgroup memory at head_dim `d`: Q, K, V and P staged as
    /// f16 with padded rows, S and one O tile per slot as f32, the row
    /// maxima, sums and five source sums.
    pub fn shared_bytes(&self, d: usize) -> u64 {
        let (kb, t) = (self.kb as usize, self.tile.side() as usize);
        let ldq = d + 8;
        let halves = BQ * ldq + 2 * kb * ldq + BQ * (kb + 8);
        let floats = BQ * (kb + 4) + self.slots as usize * t * t + BQ * 7;
        (2 * halves + 4 * floats + 4) as u64
    }

    /// O tiles per slot at head_dim `d`, if the slots divide them.
    fn o_per_slot(&self, d: usize) -> Option<usize> {
        let t = self.tile.side() as usize;
        let n = (BQ / t) * (d / t);
        let s = self.slots as usize;
        (s > 0 && n % s == 0 && n / s <= MAX_OA).then_some(n / s)
    }

    /// Check against the adapter and head_dim; returns the invocations per
    /// workgroup.
    pub fn check(&self, gpu: &dyn Gpu, k: &str, d: usize) -> Result<u32> {
        if !coop_tiles(gpu).contains(&self.tile) {
            return Err(Error::MissingFeature {
                kernel: k.to_string(),
                feature: self.tile.feature(),
                adapter: gpu.adapter_info().name.clone(),
            });
        }
        let side = self.tile.side() as usize;
        if d % side != 0 {
            return Err(Error::arg(
                k,
                "head_dim",
                format!("the matrix-unit kernel with {side}x{side} tiles needs head_dim % {side} == 0, not {d}"),
            ));
        }
        if !matches!(self.kb, 32 | 64) || self.kv_split == 0 || self.o_per_slot(d).is_none() {
            return Err(Error::arg(
                k,
                "strategy",
                format!(
                    "unsupported attention tile {} at head_dim {d}: kb 32 or 64, slots dividing the \
                     {} O tiles into at most {MAX_OA} each, kv_split >= 1",
                    self.name(),
                    (BQ / side) * (d / side)
                ),
            ));
        }
        let wg = self.slots * lanes(gpu);
        gpu::check_workgroup(gpu, k, "strategy", wg, self.shared_bytes(d))?;
        Ok(wg)
    }
}

/// The matrix-unit attention kernel the fixed heuristics pick at head_dim
/// `d`: the largest tile dividing `d`, 64 keys per block where workgroup
/// memory allows (else 32), the most slots (4, 2, 1) that divide the O
/// tiles; with `split` (steered query tiles that see far more keys than the
/// others) their key lists in two shares on GPUs (software adapters run
/// workgroups one per core: nothing to balance).
pub fn coop_heuristic(gpu: &dyn Gpu, d: usize, split: bool) -> Option<AttnCoop> {
    let tile = coop_tiles(gpu)
        .into_iter()
        .rfind(|t| d % t.side() as usize == 0)?;
    let kv_split = if split && gpu.adapter_info().device_type != wgpu::DeviceType::Cpu {
        2
    } else {
        1
    };
    [64, 32]
        .into_iter()
        .flat_map(|kb| {
            [4, 2, 1].map(|slots| AttnCoop {
                tile,
                kb,
                slots,
                kv_split,
            })
        })
        .find(|c| c.check(gpu, "attention", d).is_ok())
}

/// The strategy `Auto` resolves to on this adapter for this head dim: at
/// f16 precision ([`crate::gpu::Precision::F16`]) the matrix units with the
/// largest tile that divides head_dim; otherwise the SIMT kernels.
/// (The launcher adds split-KV for launches that ask for it,
/// [`AttentionArgs::split_steered`].)
/// `EWAM_ATTENTION=tiled` (or `subgroup`) overrides the per-adapter choice,
/// to turn a fast path off on a driver that misbehaves or to compare them.
pub fn auto_strategy(gpu: &dyn Gpu, head_dim: usize) -> AttentionStrategy {
    match crate::gpu::env_override("EWAM_ATTENTION") {
        Some("tiled") => return AttentionStrategy::Tiled,
        Some("subgroup")
            if head_dim % SUBGROUP_HEAD_DIM_MULTIPLE == 0
                && crate::gpu::subgroup_available(gpu) =>
        {
            return AttentionStrategy::Subgroup
        }
        _ => {}
    }
    if gpu.precision() == crate::gpu::Precision::F16 {
        if let Some(c) = coop_heuristic(gpu, head_dim, false) {
            return AttentionStrategy::Coop(c);
        }
    }
    if gpu.adapter_info().device_type == wgpu::DeviceType::Cpu
        && crate::gpu::subgroup_available(gpu)
        && head_dim % SUBGROUP_HEAD_DIM_MULTIPLE == 0
    {
        AttentionStrategy::Subgroup
    } else {
        AttentionStrategy::Tiled
    }
}

/// What the tuner keys an attention launch by: heads, head dim, K/V storage,
/// the precision and the query tiles of the launch (the tile lists' content
/// varies per call; their count, which sets how many workgroups run, does
/// not). Timed on a self-attention over that many tiles of rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttentionShape {
    pub heads: usize,
    pub head_dim: usize,
    pub kv_f16: bool,
    pub precision: crate::gpu::Precision,
    pub query_tiles: usize,
}

impl AttentionShape {
    /// The cache key: `attention h24 d128 kv-f32 f16 q17`.
    pub fn key(&self) -> String {
        format!(
            "attention h{} d{} kv-{} {} q{}",
            self.heads,
            self.head_dim,
            if self.kv_f16 { "f16" } else { "f32" },
            self.precision,
            self.query_tiles
        )
    }
}

impl AttentionStrategy {
    /// A stable name (tuner cache, reports): `tiled`, `subgroup`,
    /// `coop16:kb64:sg4:kv1` ([`AttnCoop::name`]), `auto`.
    pub fn name(&self) -> String {
        match self {
            AttentionStrategy::Auto => "auto".into(),
            AttentionStrategy::Tiled => "tiled".into(),
            AttentionStrategy::Subgroup => "subgroup".into(),
            AttentionStrategy::Coop(c) => c.name(),
        }
    }

    /// The strategy of a [`AttentionStrategy::name`].
    pub fn parse(name: &str) -> Option<AttentionStrategy> {
        Some(match name {
            "auto" => AttentionStrategy::Auto,
            "tiled" => AttentionStrategy::Tiled,
            "subgroup" => AttentionStrategy::Subgroup,
            _ => AttentionStrategy::Coop(AttnCoop::parse(name)?),
        })
    }
}

/// The kernels that can run attention of this class: at f16 every
/// matrix-unit override set (tile dividing the head dim, 32 or 64 keys per
/// block, 1, 2 or 4 slots) that fits the adapter; at f32 the tiled and
/// (with subgroups, head dim a multiple of 32) subgroup kernels.
pub fn candidates(gpu: &dyn Gpu, s: &AttentionShape) -> Vec<AttentionStrategy> {
    match s.precision {
        crate::gpu::Precision::F16 => {
            let mut v = Vec::new();
            for tile in coop_tiles(gpu).into_iter().rev() {
                for kb in [64, 32] {
                    for slots in [4, 2, 1] {
                        let c = AttnCoop {
                            tile,
                            kb,
                            slots,
                            kv_split: 1,
                        };
                        if c.check(gpu, "attention", s.head_dim).is_ok() {
                            v.push(AttentionStrategy::Coop(c));
                        }
                    }
                }
            }
            v
        }
        crate::gpu::Precision::F32 => {
            let mut v = vec![AttentionStrategy::Tiled];
            if s.head_dim % SUBGROUP_HEAD_DIM_MULTIPLE == 0 && crate::gpu::subgroup_available(gpu) {
                v.push(AttentionStrategy::Subgroup);
            }
            v
        }
    }
}

/// Everything an attention launch needs. Input 4 is the injection input.
#[derive(Debug, Clone)]
pub struct AttentionArgs<'a> {
    pub label: &'a str,
    pub heads: usize,
    pub head_dim: usize,
    pub inputs: [Option<&'a Tensor>; 5],
    pub out: &'a Tensor,
    pub qtiles: &'a Tensor,
    pub ktiles: &'a Tensor,
    /// Query tiles to dispatch (the list may hold fewer; extra workgroups
    /// see `nq = 0` and exit).
    pub n_qtiles: usize,
    pub telemetry: Option<TelemetryOut<'a>>,
    /// u32 `[1]` holding the current step (telemetry and injection offsets).
    pub step: Option<&'a Tensor>,
    pub hide_mask: u32,
    pub inject: Option<Inject>,
    /// K/V inputs hold packed f16 (Q rows must then live in an f32 input).
    pub kv_f16: bool,
    /// The steered query tiles see far more keys than the others: the
    /// matrix-unit kernel may split their key lists over several workgroups
    /// and merge them in a second pass (split-KV).
    pub split_steered: bool,
    pub strategy: AttentionStrategy,
}

impl<'a> AttentionArgs<'a> {
    /// A launch without telemetry, interventions or injection, f32 K/V, the
    /// adapter's kernel; set the other fields with struct update syntax.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        label: &'a str,
        heads: usize,
        head_dim: usize,
        inputs: [Option<&'a Tensor>; 5],
        out: &'a Tensor,
        qtiles: &'a Tensor,
        ktiles: &'a Tensor,
        n_qtiles: usize,
    ) -> Self {
        AttentionArgs {
            label,
            heads,
            head_dim,
            inputs,
            out,
            qtiles,
            ktiles,
            n_qtiles,
            telemetry: None,
            step: None,
            hide_mask: 0,
            inject: None,
            kv_f16: false,
            split_steered: false,
            strategy: AttentionStrategy::Auto,
        }
    }
}

/// The parameter block for `a` (rewrite it per call with
/// [`Dispatch::rewrite_params`] when the hide mask or injection change).
pub fn attention_params(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> Result<Params> {
    let k = format!("attention `{}`", a.label);
    let mut input_off = [0u32; 5];
    for (i, s) in a.inputs.iter().enumerate() {
        if let Some(t) = s {
            input_off[i] = bind_storage(gpu, &k, &format!("input {i}"), t)?.elem_offset;
        }
    }
    let o_off = bind_storage(gpu, &k, "out", a.out)?.elem_offset;
    let (tel_base, tel_step_stride) = match &a.telemetry {
        Some(t) => (
            bind_storage(gpu, &k, "telemetry", t.buffer)?.elem_offset as usize + t.base,
            t.step_stride,
        ),
        None => (0, 0),
    };
    Ok(Params {
        heads: a.heads as u32,
        n_qtiles: a.n_qtiles as u32,
        scale: 1.0 / (a.head_dim as f32).sqrt(),
        hide_mask: a.hide_mask,
        inject_mask: a.inject.map_or(0, |i| i.sources),
        inject_base: a.inject.map_or(0, |i| i.base as u32),
        inject_step_stride: a.inject.map_or(0, |i| i.step_stride as u32),
        inject_ld: a.inject.map_or(0, |i| i.ld as u32),
        tel_base: tel_base as u32,
        tel_step_stride: tel_step_stride as u32,
        input_off,
        o_off,
    })
}

/// The dtypes of the bound inputs and the vec4 alignment of their element
/// offsets (4 for f32, 8 for packed f16 K/V).
fn check_slots(gpu: &dyn Gpu, k: &str, a: &AttentionArgs<'_>) -> Result<()> {
    let unit = if a.kv_f16 { F16_PER_VEC4 } else { F32_PER_VEC4 };
    for (i, s) in a.inputs.iter().enumerate() {
        if let Some(t) = s {
            let want: &[Dtype] = if a.kv_f16 && i != 4 {
                &[Dtype::F16, Dtype::F32]
            } else {
                &[Dtype::F32]
            };
            t.expect_dtype(k, &format!("input {i}"), want)?;
            let off = bind_storage(gpu, k, &format!("input {i}"), t)?.elem_offset as usize;
            let u = if t.dtype == Dtype::F16 {
                unit
            } else {
                F32_PER_VEC4
            };
            if off % u != 0 {
                return Err(Error::arg(
                    k,
                    format!("input {i}"),
                    format!("element offset {off} not a multiple of {u}"),
                ));
            }
        }
    }
    Ok(())
}

/// The strategy that runs (resolving `Auto`: the environment override,
/// the tuner's choice, the heuristics; split-KV added where the launch
/// asks for it).
fn resolve(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> AttentionStrategy {
    let d = a.head_dim;
    let s = match a.strategy {
        AttentionStrategy::Auto if crate::gpu::env_override("EWAM_ATTENTION").is_some() => {
            auto_strategy(gpu, d)
        }
        AttentionStrategy::Auto => {
            let shape = AttentionShape {
                heads: a.heads,
                head_dim: d,
                kv_f16: a.kv_f16,
                precision: gpu.precision(),
                query_tiles: a.n_qtiles,
            };
            gpu.tuned(&shape)
                .and_then(|s| AttentionStrategy::parse(&s))
                .unwrap_or_else(|| auto_strategy(gpu, d))
        }
        s => return s,
    };
    match s {
        AttentionStrategy::Coop(c) if a.split_steered => {
            let kv_split = coop_heuristic(gpu, d, true).map_or(1, |h| h.kv_split);
            AttentionStrategy::Coop(AttnCoop { kv_split, ..c })
        }
        s => s,
    }
}

/// Validate the launch's arguments (everything but the strategy).
fn check_args(gpu: &dyn Gpu, k: &str, a: &AttentionArgs<'_>) -> Result<()> {
    let d = a.head_dim;
    if !(HEAD_DIM_MULTIPLE..=MAX_HEAD_DIM).contains(&d) || d % HEAD_DIM_MULTIPLE != 0 {
        return Err(Error::arg(
            k,
            "head_dim",
            format!("{d} (multiple of {HEAD_DIM_MULTIPLE}, at most {MAX_HEAD_DIM})"),
        ));
    }
    if a.heads == 0 {
        return Err(Error::arg(k, "heads", "must be > 0"));
    }
    check_slots(gpu, k, a)?;
    a.out.expect_dtype(k, "out", &[Dtype::F32, Dtype::F16])?;
    a.qtiles.expect_dtype(k, "qtiles", &[Dtype::U32])?;
    a.ktiles.expect_dtype(k, "ktiles", &[Dtype::U32])?;
    a.qtiles.expect_len(k, "qtiles", a.n_qtiles * QT)?;
    if a.inject.is_some() && a.inputs[4].is_none() {
        return Err(Error::arg(k, "inject", "injection needs input 4 bound"));
    }
    if (a.telemetry.is_some() || a.inject.is_some()) && a.step.is_none() {
        return Err(Error::arg(
            k,
            "step",
            "telemetry and injection need the step buffer",
        ));
    }
    let limits = gpu.limits();
    if limits.max_storage_buffers_per_shader_stage < 11 {
        return Err(Error::Limit {
            kernel: k.to_string(),
            argument: "bindings".into(),
            limit: "max_storage_buffers_per_shader_stage",
            value: 11,
            max: limits.max_storage_buffers_per_shader_stage as u64,
        });
    }
    Ok(())
}

/// The pipeline of `strategy`, after its checks.
fn key_of(
    gpu: &dyn Gpu,
    k: &str,
    a: &AttentionArgs<'_>,
    strategy: AttentionStrategy,
) -> Result<PipelineKey> {
    let d = a.head_dim;
    let key = match strategy {
        AttentionStrategy::Coop(c) => coop_key(gpu, k, d, c, "attention_coop")?,
        AttentionStrategy::Subgroup => {
            if d % SUBGROUP_HEAD_DIM_MULTIPLE != 0 {
                return Err(Error::arg(
                    k,
                    "strategy",
                    format!(
                        "the subgroup kernel needs head_dim % {SUBGROUP_HEAD_DIM_MULTIPLE} == 0, not {d}"
                    ),
                ));
            }
            if !crate::gpu::subgroup_available(gpu) {
                return Err(Error::MissingFeature {
                    kernel: k.to_string(),
                    feature: "subgroups (at least 8 lanes)",
                    adapter: gpu.adapter_info().name.clone(),
                });
            }
            PipelineKey::new(&shaders::ATTENTION_SUBGROUP, "attention_subgroup")
        }
        _ => PipelineKey::new(&shaders::ATTENTION, "attention"),
    };
    let key = key
        .with("D", d as u32)
        .with("KV_F16", if a.kv_f16 { 1.0 } else { 0.0 })
        .with("TELEMETRY", if a.telemetry.is_some() { 1.0 } else { 0.0 });
    Ok(match strategy {
        AttentionStrategy::Coop(_) => {
            key.with("O_F16", if a.out.dtype == Dtype::F16 { 1.0 } else { 0.0 })
        }
        _ => key,
    })
}

/// The bound storage tensors of one launch.
struct Bound {
    inputs: Vec<Option<gpu::Bound>>,
    out: gpu::Bound,
    qtiles: gpu::Bound,
    ktiles: gpu::Bound,
    tel: Option<gpu::Bound>,
    step: Option<gpu::Bound>,
}

fn bind(gpu: &dyn Gpu, k: &str, a: &AttentionArgs<'_>) -> Result<Bound> {
    let mut inputs = Vec::new();
    for (i, s) in a.inputs.iter().enumerate() {
        inputs.push(
            s.map(|t| bind_storage(gpu, k, &format!("input {i}"), t))
                .transpose()?,
        );
    }
    let b = Bound {
        inputs,
        out: bind_storage(gpu, k, "out", a.out)?,
        qtiles: bind_storage(gpu, k, "qtiles", a.qtiles)?,
        ktiles: bind_storage(gpu, k, "ktiles", a.ktiles)?,
        tel: a
            .telemetry
            .as_ref()
            .map(|t| bind_storage(gpu, k, "telemetry", t.buffer))
            .transpose()?,
        step: a
            .step
            .map(|t| bind_storage(gpu, k, "step", t))
            .transpose()?,
    };
    if b.qtiles.elem_offset != 0
        || b.ktiles.elem_offset != 0
        || b.step.as_ref().is_some_and(|b| b.elem_offset != 0)
    {
        return Err(Error::arg(
            k,
            "qtiles/ktiles/step",
            "must start at an aligned offset",
        ));
    }
    Ok(b)
}

/// Validate and build the attention dispatches (grid: query tiles x heads,
/// x key-list shares with split-KV, which adds the pass that merges them).
pub fn attention_gpu(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> Result<Vec<Dispatch>> {
    let k = format!("attention `{}`", a.label);
    check_args(gpu, &k, a)?;
    let params = attention_params(gpu, a)?;
    let b = bind(gpu, &k, a)?;
    let strategy = resolve(gpu, a);
    let o_f16 = a.out.dtype == Dtype::F16;
    if o_f16 && !matches!(strategy, AttentionStrategy::Coop(_)) {
        return Err(Error::arg(
            &k,
            "out",
            format!(
                "an f16 output runs on the matrix-unit kernel only, not {}",
                strategy.name()
            ),
        ));
    }
    if o_f16 && b.out.elem_offset % 2 != 0 {
        return Err(Error::arg(
            &k,
            "out",
            "an f16 output must start at an even element",
        ));
    }
    let key = key_of(gpu, &k, a, strategy)?;
    let coop = match strategy {
        AttentionStrategy::Coop(c) => Some(c),
        _ => None,
    };
    let splits = coop.map_or(1, |c| c.kv_split);
    let part = match coop {
        Some(c) if c.kv_split > 1 => {
            let per = (BQ * (a.head_dim + 7) * 4) as u64;
            let n = a.n_qtiles.max(1) as u64 * a.heads as u64 * c.kv_split as u64;
            Some(gpu.scratch(n * per)?)
        }
        _ => None,
    };
    let dummy = gpu.dummy();
    let tel = || gpu::resource_or(&b.tel, gpu.dummy_rw());
    let step = || gpu::resource_or(&b.step, dummy);
    let mut bindings: Vec<(u32, wgpu::BindingResource)> = Vec::new();
    for (i, bi) in b.inputs.iter().enumerate() {
        bindings.push((1 + i as u32, gpu::resource_or(bi, dummy)));
    }
    // An f16 output is written through binding 12 as packed words.
    let (out32, out16) = if o_f16 {
        (gpu.dummy_rw().as_entire_binding(), b.out.resource())
    } else {
        (b.out.resource(), gpu.dummy_rw().as_entire_binding())
    };
    bindings.push((6, out32));
    bindings.push((7, b.qtiles.resource()));
    bindings.push((8, b.ktiles.resource()));
    bindings.push((9, tel()));
    bindings.push((10, step()));
    if coop.is_some() {
        let res = part.as_ref().map_or_else(
            || gpu.dummy_rw().as_entire_binding(),
            |p| p.as_entire_binding(),
        );
        bindings.push((11, res));
        bindings.push((12, out16));
    }
    let label = format!("attention:{}", a.label);
    let mut main = gpu::build(
        gpu,
        Launch {
            label: label.clone(),
            family: Family::Attention,
            key,
            workgroups: [a.n_qtiles.max(1) as u32, a.heads as u32, splits],
            flops: 0,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, &label, &params)),
            bindings,
        },
    )?;
    main.tile = Some(tile_info(strategy, a.head_dim));
    let mut out = vec![main];
    if let (Some(c), Some(part)) = (coop, &part) {
        let combine = format!("{label}.combine");
        let ckey = coop_key(gpu, &k, a.head_dim, c, "attention_combine")?
            .with("D", a.head_dim as u32)
            .with("TELEMETRY", if a.telemetry.is_some() { 1.0 } else { 0.0 })
            .with("O_F16", if o_f16 { 1.0 } else { 0.0 });
        let (out32, out16) = if o_f16 {
            (gpu.dummy_rw().as_entire_binding(), b.out.resource())
        } else {
            (b.out.resource(), gpu.dummy_rw().as_entire_binding())
        };
        let mut merge = gpu::build(
            gpu,
            Launch {
                label: combine.clone(),
                family: Family::Attention,
                key: ckey,
                workgroups: [a.n_qtiles.max(1) as u32, a.heads as u32, 1],
                flops: 0,
                weight_bytes: 0,
                params: Some(gpu::uniform(gpu, &combine, &params)),
                bindings: vec![
                    (6, out32),
                    (7, b.qtiles.resource()),
                    (9, tel()),
                    (10, step()),
                    (11, part.as_entire_binding()),
                    (12, out16),
                ],
            },
        )?;
        let mut info = tile_info(strategy, a.head_dim);
        info.kernel = "coop-flash-merge".into();
        merge.tile = Some(info);
        out.push(merge);
    }
    Ok(out)
}

/// What the plan report says of an attention launch of `strategy`.
fn tile_info(strategy: AttentionStrategy, d: usize) -> TileInfo {
    let (kernel, wg_tile, subgroups, acc, split) = match strategy {
        AttentionStrategy::Coop(c) => {
            let t = c.tile.side() as usize;
            let oa = (BQ / t) * (d / t) / c.slots.max(1) as usize;
            (
                "coop-flash",
                [BQ as u32, c.kb, d as u32],
                c.slots,
                oa as u32,
                c.kv_split,
            )
        }
        AttentionStrategy::Subgroup => ("simt-subgroup", [BQ as u32, 16, d as u32], 0, 0, 1),
        _ => ("simt-tiled", [BQ as u32, 16, d as u32], 0, 0, 1),
    };
    TileInfo {
        kernel: kernel.into(),
        config: strategy.name(),
        m: 0,
        n: 0,
        k: d,
        matrix_units: matches!(strategy, AttentionStrategy::Coop(_)),
        wg_tile,
        subgroups,
        accumulators: acc,
        split_k: split,
        global_bytes: 0,
        dram_bytes: 0,
    }
}

/// The pipeline of entry `entry` of the matrix-unit kernel `c`, after its
/// checks (the adapter's tile, head_dim a multiple of the side, the slots,
/// workgroup size and memory).
fn coop_key(
    gpu: &dyn Gpu,
    k: &str,
    d: usize,
    c: AttnCoop,
    entry: &'static str,
) -> Result<PipelineKey> {
    let wg = c.check(gpu, k, d)?;
    let shader = match c.tile {
        CoopTile::T8 => &shaders::ATTENTION_COOP8,
        CoopTile::T16 => &shaders::ATTENTION_COOP16,
    };
    Ok(PipelineKey::new(shader, entry)
        .with("WG", wg)
        .with("SLOTS", c.slots)
        .with("KB", c.kb)
        .with("KV_SPLIT", c.kv_split))
}

/// FLOPs of the visited tiles (`4 * pairs * head_dim * heads`: QK^T and PV).
pub fn attention_flops(pairs: u64, heads: usize, head_dim: usize) -> u64 {
    4 * pairs * (heads * head_dim) as u64
}
