//! From a recording to dispatch lists: lay the sections out into lists,
//! compute every temporary's live interval from the ops that name it, place
//! temporaries by those intervals ([`super::arena`]), allocate the other
//! buffers, and build every launch (bind groups included) once.

use std::collections::HashMap;

use ewam_kernels::{Dispatch, Error, Result, Tensor};

use super::arena::{ArenaBuilder, Live, Temp};
use super::recorder::{Class, Graph, Init, Val};
use crate::context::Context;

/// The resolved tensor of every declared buffer.
#[derive(Debug, Default)]
pub struct Env {
    tensors: Vec<Tensor>,
}

impl Env {
    /// The real tensor behind `v`.
    pub fn t(&self, v: &Val) -> Result<Tensor> {
        let base = self
            .tensors
            .get(v.id.0)
            .ok_or_else(|| Error::Internal(format!("graph buffer {} not resolved", v.id.0)))?;
        if v.offset == 0 && v.shape == base.shape {
            return Ok(base.clone());
        }
        base.slice(v.offset, &v.shape, &base.name)
    }

    /// The real tensors behind `vals` (an op's launcher prologue).
    pub fn ts<const N: usize>(&self, vals: [&Val; N]) -> Result<[Tensor; N]> {
        let ts = vals
            .into_iter()
            .map(|v| self.t(v))
            .collect::<Result<Vec<_>>>()?;
        ts.try_into()
            .map_err(|_| Error::Internal("tensor count".into()))
    }

    /// The real tensor behind `v`, when there is one.
    pub fn opt(&self, v: Option<&Val>) -> Result<Option<Tensor>> {
        v.map(|v| self.t(v)).transpose()
    }
}

/// Which sections, in which order, make each dispatch list.
pub struct Layout<'a> {
    pub lists: Vec<(&'static str, Vec<&'a str>)>,
}

/// Device bytes by lifetime class.
#[derive(Debug, Clone, Copy, Default)]
pub struct Memory {
    /// Temporaries after liveness sharing, and what they would take unshared.
    pub temporaries: u64,
    pub temporaries_unshared: u64,
    pub persistent: u64,
    pub caches: u64,
}

/// Where a marked op's dispatches ended up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placed {
    pub list: usize,
    pub first: usize,
    pub count: usize,
}

/// A resolved recording.
pub struct Resolved {
    pub env: Env,
    /// Dispatch lists in [`Layout`] order.
    pub lists: Vec<Vec<Dispatch>>,
    pub marks: HashMap<String, Placed>,
    pub memory: Memory,
}

impl Resolved {
    /// Where the op marked `name` is.
    pub fn mark(&self, name: &str) -> Result<Placed> {
        self.marks
            .get(name)
            .copied()
            .ok_or_else(|| Error::Internal(format!("no op marked `{name}`")))
    }
}

/// The ops of each list in order: `(list, op index)`.
fn order(g: &Graph, layout: &Layout<'_>) -> Result<Vec<(usize, usize)>> {
    let mut out = Vec::with_capacity(g.ops.len());
    for (li, (_, sections)) in layout.lists.iter().enumerate() {
        for s in sections {
            out.extend(
                g.ops
                    .iter()
                    .enumerate()
                    .filter(|(_, op)| op.section == *s)
                    .map(|(i, _)| (li, i)),
            );
        }
    }
    let placed: usize = out.len();
    if placed != g.ops.len() {
        let lost: Vec<&str> = g
            .ops
            .iter()
            .map(|o| o.section)
            .filter(|s| !layout.lists.iter().any(|(_, l)| l.contains(s)))
            .collect();
        return Err(Error::Internal(format!(
            "ops in sections no list holds: {lost:?}"
        )));
    }
    Ok(out)
}

/// The live interval of every temporary over the op sequence `order`.
fn liveness(g: &Graph, order: &[(usize, usize)]) -> Vec<Live> {
    let mut live: Vec<Live> = vec![None; g.bufs.len()];
    for (pos, &(_, op)) in order.iter().enumerate() {
        for id in g.ops[op].kernel.uses() {
            let l = &mut live[id.0];
            *l = Some(l.map_or((pos, pos), |(first, _)| (first, pos)));
        }
    }
    live
}

/// Allocate every buffer: externals as given, persistent and cache buffers on
/// their own, temporaries in one arena placed by `live`.
fn allocate(ctx: &Context, g: &Graph, live: &[Live], label: &str) -> Result<(Env, Memory)> {
    let mut arena = ArenaBuilder::new();
    // Each temporary's arena handle, and its live interval in declaration order.
    let mut handles: Vec<Option<Temp>> = vec![None; g.bufs.len()];
    let mut temp_live = Vec::new();
    for (i, b) in g.bufs.iter().enumerate() {
        if b.class == Class::Temporary {
            handles[i] = Some(arena.declare(&b.name, &b.shape, b.dtype));
            temp_live.push(live[i]);
        }
    }
    let arena = arena.build(ctx, label, &temp_live)?;
    let mut memory = Memory {
        temporaries: arena.bytes,
        temporaries_unshared: arena.unshared_bytes,
        ..Default::default()
    };
    let mut tensors = Vec::with_capacity(g.bufs.len());
    for (b, handle) in g.bufs.iter().zip(&handles) {
        let t = match (handle, &b.init) {
            (Some(h), _) => arena.get(*h).clone(),
            (_, Init::Tensor(t)) => t.clone(),
            (_, Init::Zeros) => ctx.zeros(&b.name, &b.shape, b.dtype)?,
            (_, Init::F32(v)) => ctx.upload_f32(&b.name, &b.shape, v)?,
            (_, Init::U32(v)) => ctx.upload_u32(&b.name, &b.shape, v)?,
        };
        match b.class {
            Class::Persistent => memory.persistent += t.byte_size(),
            Class::Cache => memory.caches += t.byte_size(),
            Class::Temporary | Class::External => {}
        }
        tensors.push(t);
    }
    Ok((Env { tensors }, memory))
}

/// Resolve `g` on `ctx` with its sections laid out by `layout`.
pub fn resolve(ctx: &Context, g: &Graph, layout: &Layout<'_>, label: &str) -> Result<Resolved> {
    let order = order(g, layout)?;
    let live = liveness(g, &order);
    let (env, memory) = allocate(ctx, g, &live, label)?;
    let mut lists: Vec<Vec<Dispatch>> = layout.lists.iter().map(|_| Vec::new()).collect();
    let mut placed: HashMap<usize, Placed> = HashMap::new();
    for &(li, op) in &order {
        let ds = g.ops[op].kernel.build(ctx, &env)?;
        placed.insert(
            op,
            Placed {
                list: li,
                first: lists[li].len(),
                count: ds.len(),
            },
        );
        lists[li].extend(ds);
    }
    let marks = g
        .marks
        .iter()
        .map(|(name, op)| (name.clone(), placed[&op.0]))
        .collect();
    Ok(Resolved {
        env,
        lists,
        marks,
        memory,
    })
}
