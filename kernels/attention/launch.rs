//! The parameter block and the GPU launcher of the attention kernels
//! (`shaders/attention.wgsl`, `shaders/attention_subgroup.wgsl`,
//! `shaders/attention_coop8.wgsl` / `attention_coop16.wgsl`).

use super::{BK, BQ, QT};
use crate::error::{Error, Result};
use crate::gemm::{coop_tiles, CoopTile};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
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
    /// The same launch with another set of sources hidden from action queries.
    pub fn with_hide_mask(mut self, mask: u32) -> Params {
        self.hide_mask = mask;
        self
    }
}

/// Injected K/V read by action queries for one source.
#[derive(Debug, Clone, Copy)]
pub struct Inject {
    /// Sources read from input 4 ([`super::Source::bit`]s).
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
    /// matrix units (cooperative matrices of this side; Q, K, V and P rounded
    /// to f16, f32 accumulation and softmax). Needs the adapter's
    /// configuration ([`crate::gemm::coop_tiles`]) and head_dim % side == 0.
    Coop(CoopTile),
}

/// The strategy `Auto` resolves to on this adapter for this head dim: at
/// f16 precision ([`crate::gpu::Precision::F16`]) the matrix units with the
/// largest tile that divides head_dim; otherwise the SIMT kernels.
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
        let shared = coop_shared_bytes(head_dim) as u64;
        let fits = shared <= gpu.limits().max_compute_workgroup_storage_size as u64;
        let tile = coop_tiles(gpu)
            .into_iter()
            .rfind(|t| head_dim % t.side() as usize == 0);
        if let (Some(t), true) = (tile, fits) {
            return AttentionStrategy::Coop(t);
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

/// What the tuner keys an attention launch by: heads, head dim, K/V storage
/// and the precision (the tile lists vary per call; the kernel's cost per
/// visited tile pair does not).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttentionShape {
    pub heads: usize,
    pub head_dim: usize,
    pub kv_f16: bool,
    pub precision: crate::gpu::Precision,
}

impl AttentionShape {
    /// The cache key: `attention h24 d128 kv-f32 f16`.
    pub fn key(&self) -> String {
        format!(
            "attention h{} d{} kv-{} {}",
            self.heads,
            self.head_dim,
            if self.kv_f16 { "f16" } else { "f32" },
            self.precision
        )
    }
}

impl AttentionStrategy {
    /// A stable name (tuner cache, reports): `tiled`, `subgroup`, `coop8`, `coop16`, `auto`.
    pub fn name(&self) -> String {
        match self {
            AttentionStrategy::Auto => "auto".into(),
            AttentionStrategy::Tiled => "tiled".into(),
            AttentionStrategy::Subgroup => "subgroup".into(),
            AttentionStrategy::Coop(t) => format!("coop{}", t.side()),
        }
    }

    /// The strategy of a [`AttentionStrategy::name`].
    pub fn parse(name: &str) -> Option<AttentionStrategy> {
        use crate::gemm::CoopTile;
        Some(match name {
            "auto" => AttentionStrategy::Auto,
            "tiled" => AttentionStrategy::Tiled,
            "subgroup" => AttentionStrategy::Subgroup,
            "coop8" => AttentionStrategy::Coop(CoopTile::T8),
            "coop16" => AttentionStrategy::Coop(CoopTile::T16),
            _ => return None,
        })
    }
}

/// The kernels that can run attention of this class: the matrix-unit tiles
/// dividing the head dim at f16 (that fit workgroup memory), the tiled and
/// (with subgroups, head dim a multiple of 32) subgroup kernels at f32.
pub fn candidates(gpu: &dyn Gpu, s: &AttentionShape) -> Vec<AttentionStrategy> {
    match s.precision {
        crate::gpu::Precision::F16 => {
            let fits = coop_shared_bytes(s.head_dim) as u64
                <= gpu.limits().max_compute_workgroup_storage_size as u64;
            coop_tiles(gpu)
                .into_iter()
                .filter(|t| fits && s.head_dim % t.side() as usize == 0)
                .map(AttentionStrategy::Coop)
                .collect()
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

/// Validate and build the attention dispatch (grid: query tiles x heads).
pub fn attention_gpu(gpu: &dyn Gpu, a: &AttentionArgs<'_>) -> Result<Dispatch> {
    let k = format!("attention `{}`", a.label);
    let d = a.head_dim;
    if !(HEAD_DIM_MULTIPLE..=MAX_HEAD_DIM).contains(&d) || d % HEAD_DIM_MULTIPLE != 0 {
        return Err(Error::arg(
            &k,
            "head_dim",
            format!("{d} (multiple of {HEAD_DIM_MULTIPLE}, at most {MAX_HEAD_DIM})"),
        ));
    }
    if a.heads == 0 {
        return Err(Error::arg(&k, "heads", "must be > 0"));
    }
    check_slots(gpu, &k, a)?;
    a.out.expect_dtype(&k, "out", &[Dtype::F32])?;
    a.qtiles.expect_dtype(&k, "qtiles", &[Dtype::U32])?;
    a.ktiles.expect_dtype(&k, "ktiles", &[Dtype::U32])?;
    a.qtiles.expect_len(&k, "qtiles", a.n_qtiles * QT)?;
    if a.inject.is_some() && a.inputs[4].is_none() {
        return Err(Error::arg(&k, "inject", "injection needs input 4 bound"));
    }
    if (a.telemetry.is_some() || a.inject.is_some()) && a.step.is_none() {
        return Err(Error::arg(
            &k,
            "step",
            "telemetry and injection need the step buffer",
        ));
    }
    let limits = gpu.limits();
    if limits.max_storage_buffers_per_shader_stage < 10 {
        return Err(Error::Limit {
            kernel: k,
            argument: "bindings".into(),
            limit: "max_storage_buffers_per_shader_stage",
            value: 10,
            max: limits.max_storage_buffers_per_shader_stage as u64,
        });
    }
    let params = attention_params(gpu, a)?;
    let dummy = gpu.dummy();
    let mut bound = Vec::new();
    for (i, s) in a.inputs.iter().enumerate() {
        bound.push(
            s.map(|t| bind_storage(gpu, &k, &format!("input {i}"), t))
                .transpose()?,
        );
    }
    let ob = bind_storage(gpu, &k, "out", a.out)?;
    let qb = bind_storage(gpu, &k, "qtiles", a.qtiles)?;
    let kb = bind_storage(gpu, &k, "ktiles", a.ktiles)?;
    let tb = a
        .telemetry
        .as_ref()
        .map(|t| bind_storage(gpu, &k, "telemetry", t.buffer))
        .transpose()?;
    let sb = a
        .step
        .map(|t| bind_storage(gpu, &k, "step", t))
        .transpose()?;
    if qb.elem_offset != 0 || kb.elem_offset != 0 || sb.as_ref().is_some_and(|b| b.elem_offset != 0)
    {
        return Err(Error::arg(
            &k,
            "qtiles/ktiles/step",
            "must start at an aligned offset",
        ));
    }
    let mut bindings: Vec<(u32, wgpu::BindingResource)> = Vec::new();
    for (i, b) in bound.iter().enumerate() {
        bindings.push((
            1 + i as u32,
            b.as_ref()
                .map_or_else(|| dummy.as_entire_binding(), |b| b.resource()),
        ));
    }
    bindings.push((6, ob.resource()));
    bindings.push((7, qb.resource()));
    bindings.push((8, kb.resource()));
    bindings.push((
        9,
        tb.as_ref()
            .map_or_else(|| gpu.dummy_rw().as_entire_binding(), |b| b.resource()),
    ));
    bindings.push((
        10,
        sb.as_ref()
            .map_or_else(|| dummy.as_entire_binding(), |b| b.resource()),
    ));
    let strategy = match a.strategy {
        AttentionStrategy::Auto if crate::gpu::env_override("EWAM_ATTENTION").is_some() => {
            auto_strategy(gpu, d)
        }
        AttentionStrategy::Auto => {
            let shape = AttentionShape {
                heads: a.heads,
                head_dim: d,
                kv_f16: a.kv_f16,
                precision: gpu.precision(),
            };
            gpu.tuned_attention(&shape)
                .unwrap_or_else(|| auto_strategy(gpu, d))
        }
        s => s,
    };
    let key = match strategy {
        AttentionStrategy::Coop(t) => coop_key(gpu, &k, d, t)?,
        AttentionStrategy::Subgroup => {
            if d % SUBGROUP_HEAD_DIM_MULTIPLE != 0 {
                return Err(Error::arg(
                    &k,
                    "strategy",
                    format!(
                        "the subgroup kernel needs head_dim % {SUBGROUP_HEAD_DIM_MULTIPLE} == 0, not {d}"
                    ),
                ));
            }
            if !crate::gpu::subgroup_available(gpu) {
                return Err(Error::MissingFeature {
                    kernel: k,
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
    let label = format!("attention:{}", a.label);
    gpu::build(
        gpu,
        Launch {
            label: label.clone(),
            family: Family::Attention,
            key,
            workgroups: [a.n_qtiles.max(1) as u32, a.heads as u32, 1],
            flops: 0,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, &label, &params)),
            bindings,
        },
    )
}

/// Bytes of workgroup memory of `shaders/common/attention_coop.wgsl` at
/// head_dim `d`: Q, K, V and P as f16, the output tile and S as f32, and the
/// per-row max, sum, correction and five telemetry sums.
fn coop_shared_bytes(d: usize) -> usize {
    2 * (BQ * d + 2 * BK * d + BQ * BK) + 4 * (BQ * d + BQ * BK + BQ * (3 + 5))
}

/// The pipeline of the matrix-unit kernel with tile `t`, after its checks:
/// the adapter's configuration, head_dim a multiple of the side, the
/// workgroup memory.
fn coop_key(gpu: &dyn Gpu, k: &str, d: usize, t: CoopTile) -> Result<PipelineKey> {
    if !coop_tiles(gpu).contains(&t) {
        return Err(Error::MissingFeature {
            kernel: k.to_string(),
            feature: match t {
                CoopTile::T8 => "cooperative matrices 8x8x8 f16 -> f32 with a fixed subgroup size",
                CoopTile::T16 => {
                    "cooperative matrices 16x16x16 f16 -> f32 with a fixed subgroup size"
                }
            },
            adapter: gpu.adapter_info().name.clone(),
        });
    }
    let side = t.side() as usize;
    if d % side != 0 {
        return Err(Error::arg(
            k,
            "head_dim",
            format!("the matrix-unit kernel with {side}x{side} tiles needs head_dim % {side} == 0, not {d}"),
        ));
    }
    let shared = coop_shared_bytes(d) as u64;
    let max = gpu.limits().max_compute_workgroup_storage_size as u64;
    if shared > max {
        return Err(Error::Limit {
            kernel: k.to_string(),
            argument: "head_dim".into(),
            limit: "max_compute_workgroup_storage_size",
            value: shared,
            max,
        });
    }
    let shader = match t {
        CoopTile::T8 => &shaders::ATTENTION_COOP8,
        CoopTile::T16 => &shaders::ATTENTION_COOP16,
    };
    Ok(PipelineKey::new(shader, "attention_coop").with("WG", gpu.adapter_info().subgroup_max_size))
}

/// FLOPs of the visited tiles (`4 * pairs * head_dim * heads`: QK^T and PV).
pub fn attention_flops(pairs: u64, heads: usize, head_dim: usize) -> u64 {
    4 * pairs * (heads * head_dim) as u64
}
