//! Non-finite checks: read-only scans of f32 tensors that flag NaN and
//! +-Inf per group (sample) into a small u32 buffer.
//!
//! - [`CheckMode::Count`] (`count_nonfinite`): `flags[g] +=` the number of
//!   non-finite elements of group `g` (the call's outputs).
//! - [`CheckMode::First`] (`first_nonfinite`): where group `g` holds any,
//!   `flags[g] = min(flags[g], step[0] * step_mul + code)`: the earliest
//!   (step, code) at which a group went non-finite (the residual streams
//!   after each block, behind a debug flag). The host resets such slots to
//!   [`NONE`].
//!
//! Group `g` is the `n` elements from element `g * x_group_stride` of `x`.
//! The test is on the bits (exponent all ones), as in the CPU reference.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};

/// Threads per workgroup: must match `@workgroup_size(64, 1, 1)` and `WG`
/// in `shaders/check.wgsl`.
pub const WG: u32 = 64;

/// Most workgroups per group (grid x): larger groups are covered by the
/// shader's grid-stride loop, so a check stays a few hundred workgroups.
pub const MAX_GROUPS_X: usize = 256;

/// A [`CheckMode::First`] slot that saw nothing non-finite.
pub const NONE: u32 = u32::MAX;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    groups: u32,
    x_off: u32,
    x_gstride: u32,
    flags_off: u32,
    code: u32,
    step_mul: u32,
    _pad0: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// What a check writes into its flag slots.
#[derive(Debug, Clone, Copy)]
pub enum CheckMode<'a> {
    /// Add the count of non-finite elements.
    Count,
    /// Lower the slot to `step[0] * step_mul + code` when any is non-finite.
    First {
        step: &'a Tensor,
        step_mul: u32,
        code: u32,
    },
}

#[derive(Debug, Clone, Copy)]
pub struct CheckArgs<'a> {
    pub label: &'a str,
    pub x: &'a Tensor,
    pub groups: usize,
    /// Elements per group.
    pub n: usize,
    /// Elements from one group's start to the next (>= `n`).
    pub x_group_stride: usize,
    /// u32 slots; group `g` writes slot `flags_offset + g`.
    pub flags: &'a Tensor,
    pub flags_offset: usize,
    pub mode: CheckMode<'a>,
}

fn u32_arg(k: &str, arg: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::arg(k, arg, format!("{v} does not fit in u32")))
}

pub fn check_finite_gpu(gpu: &dyn Gpu, a: &CheckArgs<'_>) -> Result<Dispatch> {
    let k = a.label;
    a.x.expect_dtype(k, "x", &[Dtype::F32])?;
    a.flags.expect_dtype(k, "flags", &[Dtype::U32])?;
    if a.groups == 0 || a.n == 0 || a.x_group_stride < a.n {
        return Err(Error::arg(
            k,
            "groups/n/x_group_stride",
            format!(
                "groups {} and n {} must be > 0, stride {} >= n",
                a.groups, a.n, a.x_group_stride
            ),
        ));
    }
    a.x.expect_len(k, "x", (a.groups - 1) * a.x_group_stride + a.n)?;
    a.flags.expect_len(k, "flags", a.flags_offset + a.groups)?;
    let xb = bind_storage(gpu, k, "x", a.x)?;
    let fb = bind_storage(gpu, k, "flags", a.flags)?;
    let (entry, code, step_mul, step) = match a.mode {
        CheckMode::Count => ("count_nonfinite", 0, 0, None),
        CheckMode::First {
            step,
            step_mul,
            code,
        } => {
            step.expect_dtype(k, "step", &[Dtype::U32])?;
            step.expect_len(k, "step", 1)?;
            (
                "first_nonfinite",
                code,
                step_mul,
                Some(bind_storage(gpu, k, "step", step)?),
            )
        }
    };
    let params = Params {
        n: u32_arg(k, "n", a.n)?,
        groups: u32_arg(k, "groups", a.groups)?,
        x_off: xb.elem_offset,
        x_gstride: u32_arg(k, "x_group_stride", a.x_group_stride)?,
        flags_off: fb.elem_offset + u32_arg(k, "flags_offset", a.flags_offset)?,
        code,
        step_mul,
        _pad0: 0,
    };
    let wg_x = a.n.div_ceil(WG as usize).min(MAX_GROUPS_X) as u32;
    let mut bindings = vec![(1, xb.resource()), (3, fb.resource())];
    if let Some(s) = &step {
        bindings.push((2, s.resource()));
    }
    gpu::build(
        gpu,
        Launch {
            label: a.label.into(),
            family: Family::Other,
            key: PipelineKey::new(&shaders::CHECK, entry),
            workgroups: [wg_x, u32_arg(k, "groups", a.groups)?, 1],
            flops: (a.groups * a.n) as u64,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, k, &params)),
            bindings,
        },
    )
}

/// Whether `v` is NaN or +-Inf (exponent bits all ones, as the shader tests).
pub fn non_finite(v: f32) -> bool {
    v.to_bits() & 0x7f80_0000 == 0x7f80_0000
}

/// CPU reference of [`CheckMode::Count`]: non-finite elements per group.
pub fn count_nonfinite_cpu(x: &[f32], groups: usize, n: usize, stride: usize) -> Vec<u32> {
    (0..groups)
        .map(|g| {
            x[g * stride..][..n]
                .iter()
                .filter(|v| non_finite(**v))
                .count() as u32
        })
        .collect()
}

/// CPU reference of [`CheckMode::First`] on `flags` (one slot per group).
pub fn first_nonfinite_cpu(
    x: &[f32],
    groups: usize,
    n: usize,
    stride: usize,
    value: u32,
    flags: &mut [u32],
) {
    for (g, c) in count_nonfinite_cpu(x, groups, n, stride).iter().enumerate() {
        if *c > 0 {
            flags[g] = flags[g].min(value);
        }
    }
}
