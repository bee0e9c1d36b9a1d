//! Greedy decoding's stop rule (SPEC section 12), one thread per sample:
//! `greedy_step` masks the samples that ended instead of branching on the
//! host, so a whole decoding loop records into one submission.
//!
//! The state `[batch * (max_tokens + 2)]` u32 is `tokens [batch,
//! max_tokens]` (`u32::MAX`, -1 as i32, after the end), `length [batch]`,
//! `done [batch]`. At step `j` (0-based), per sample `b`: step 0 resets its
//! row; a sample already done stays as it is; else id `ids[b]` ends it when
//! it is one of `ends` (not written), or goes to `tokens[b, j]` and counts.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{Dtype, Tensor};

/// Threads per workgroup: must match `@workgroup_size(64, 1, 1)` of
/// `shaders/greedy.wgsl`.
pub const WG: u32 = 64;

/// The token slot after a sample's end (`-1` as i32).
pub const NO_TOKEN: u32 = u32::MAX;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    max_tokens: u32,
    step: u32,
    n_end: u32,
    ids_off: u32,
    end_off: u32,
    state_off: u32,
    _pad: u32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

#[derive(Debug, Clone, Copy)]
pub struct GreedyArgs<'a> {
    /// u32 `[batch]`: this step's argmax.
    pub ids: &'a Tensor,
    /// u32 `[n_end]` (at least one).
    pub ends: &'a Tensor,
    /// u32 `[batch * (max_tokens + 2)]`, see the module docs.
    pub state: &'a Tensor,
    pub batch: usize,
    pub max_tokens: usize,
    pub step: usize,
}

/// Elements of the state of `batch` samples of `max_tokens`.
pub fn state_len(batch: usize, max_tokens: usize) -> usize {
    batch * (max_tokens + 2)
}

pub fn greedy_step_gpu(gpu: &dyn Gpu, a: &GreedyArgs<'_>) -> Result<Dispatch> {
    let k = "greedy_step";
    a.ids.expect_dtype(k, "ids", &[Dtype::U32])?;
    a.ends.expect_dtype(k, "ends", &[Dtype::U32])?;
    a.state.expect_dtype(k, "state", &[Dtype::U32])?;
    if a.batch == 0 || a.max_tokens == 0 {
        return Err(Error::arg(k, "batch/max_tokens", "must be > 0"));
    }
    if a.step >= a.max_tokens {
        return Err(Error::arg(
            k,
            "step",
            format!("{} is past max_tokens {}", a.step, a.max_tokens),
        ));
    }
    if a.ends.numel() == 0 {
        return Err(Error::arg(k, "ends", "needs at least one end id"));
    }
    let n = state_len(a.batch, a.max_tokens);
    if n > u32::MAX as usize {
        return Err(Error::arg(k, "state", format!("{n} elements overflow u32")));
    }
    a.ids.expect_len(k, "ids", a.batch)?;
    a.state.expect_len(k, "state", n)?;
    check_no_alias(
        k,
        &[("state", a.state)],
        &[("ids", a.ids), ("ends", a.ends)],
    )?;
    let ib = bind_storage(gpu, k, "ids", a.ids)?;
    let eb = bind_storage(gpu, k, "ends", a.ends)?;
    let sb = bind_storage(gpu, k, "state", a.state)?;
    let params = Params {
        batch: a.batch as u32,
        max_tokens: a.max_tokens as u32,
        step: a.step as u32,
        n_end: a.ends.numel() as u32,
        ids_off: ib.elem_offset,
        end_off: eb.elem_offset,
        state_off: sb.elem_offset,
        _pad: 0,
    };
    gpu::build(
        gpu,
        Launch {
            label: k.into(),
            family: Family::Other,
            key: PipelineKey::new(&shaders::GREEDY, "greedy_step"),
            workgroups: [(a.batch as u32).div_ceil(WG), 1, 1],
            flops: 0,
            weight_bytes: 0,
            params: Some(gpu::uniform(gpu, k, &params)),
            bindings: vec![(1, ib.resource()), (2, eb.resource()), (3, sb.resource())],
        },
    )
}

/// CPU reference of one step on `state` (see the module docs).
pub fn greedy_step_cpu(
    state: &mut [u32],
    ids: &[u32],
    ends: &[u32],
    max_tokens: usize,
    step: usize,
) {
    let batch = ids.len();
    for (b, &id) in ids.iter().enumerate() {
        let (len, done) = (batch * max_tokens + b, batch * max_tokens + batch + b);
        if step == 0 {
            state[b * max_tokens..(b + 1) * max_tokens].fill(NO_TOKEN);
            state[len] = 0;
            state[done] = 0;
        }
        if state[done] != 0 {
            continue;
        }
        if ends.contains(&id) {
            state[done] = 1;
            continue;
        }
        state[b * max_tokens + step] = id;
        state[len] += 1;
    }
}
