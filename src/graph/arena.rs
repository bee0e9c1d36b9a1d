//! Intermediate buffers placed by liveness.
//!
//! A plan declares every temporary with the interval of op indices in which
//! it is live (`first..=last`). [`ArenaBuilder::build`] places them in one
//! device buffer, greedily (largest first, lowest offset that overlaps no
//! placed temporary whose interval intersects), so temporaries that are never
//! live at the same time share memory. The result is a set of [`Tensor`]
//! views created once; bind groups built on them stay valid for the plan's
//! lifetime.

use std::sync::Arc;

use ewam_kernels::{Dtype, Error, Gpu, Result, Tensor};

use crate::context::Context;

/// Handle of a declared temporary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Temp(usize);

#[derive(Debug, Clone)]
struct Item {
    name: String,
    shape: Vec<usize>,
    dtype: Dtype,
    bytes: u64,
    first: usize,
    last: usize,
}

/// Collects temporaries and their live intervals.
#[derive(Debug, Default)]
pub struct ArenaBuilder {
    items: Vec<Item>,
}

/// Placement alignment: the largest `min_storage_buffer_offset_alignment`
/// WebGPU allows, so views bind at their own offsets on every adapter.
pub const ALIGN: u64 = 256;

impl ArenaBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Declare a temporary live from op `first` to op `last` inclusive.
    pub fn declare(
        &mut self,
        name: &str,
        shape: &[usize],
        dtype: Dtype,
        first: usize,
        last: usize,
    ) -> Temp {
        let n: usize = shape.iter().product();
        self.items.push(Item {
            name: name.into(),
            shape: shape.to_vec(),
            dtype,
            bytes: dtype.bytes_for(n).max(4),
            first: first.min(last),
            last: first.max(last),
        });
        Temp(self.items.len() - 1)
    }

    /// Byte offsets of every item, and the total size.
    fn place(&self) -> (Vec<u64>, u64) {
        let mut order: Vec<usize> = (0..self.items.len()).collect();
        order.sort_by(|&a, &b| {
            self.items[b]
                .bytes
                .cmp(&self.items[a].bytes)
                .then(a.cmp(&b))
        });
        let mut offsets = vec![0u64; self.items.len()];
        let mut placed: Vec<usize> = Vec::new();
        let mut total = 0u64;
        for &i in &order {
            let it = &self.items[i];
            // Memory ranges of placed items whose lifetimes intersect this one.
            let mut busy: Vec<(u64, u64)> = placed
                .iter()
                .filter(|&&j| {
                    let o = &self.items[j];
                    o.first <= it.last && it.first <= o.last
                })
                .map(|&j| (offsets[j], offsets[j] + self.items[j].bytes))
                .collect();
            busy.sort();
            let mut off = 0u64;
            for (s, e) in busy {
                if off + it.bytes <= s {
                    break;
                }
                off = off.max(e.div_ceil(ALIGN) * ALIGN);
            }
            offsets[i] = off;
            total = total.max(off + it.bytes);
            placed.push(i);
        }
        (offsets, total.div_ceil(ALIGN) * ALIGN)
    }

    /// Bytes the temporaries would need without sharing.
    pub fn unshared_bytes(&self) -> u64 {
        self.items
            .iter()
            .map(|i| i.bytes.div_ceil(ALIGN) * ALIGN)
            .sum()
    }

    /// Allocate the arena buffer and its views.
    pub fn build(self, ctx: &Context, label: &str) -> Result<Arena> {
        let (offsets, total) = self.place();
        let max = ctx.limits().max_buffer_size;
        if total > max {
            return Err(Error::Limit {
                kernel: format!("plan `{label}`"),
                argument: "intermediate buffers".into(),
                limit: "max_buffer_size",
                value: total,
                max,
            });
        }
        let base = ctx.empty(label, &[(total / 4) as usize], Dtype::F32)?;
        let buffer: Arc<wgpu::Buffer> = base.buffer.clone();
        let unshared = self.unshared_bytes();
        let tensors = self
            .items
            .iter()
            .zip(&offsets)
            .map(|(it, &off)| Tensor {
                buffer: buffer.clone(),
                offset: off,
                shape: it.shape.clone(),
                dtype: it.dtype,
                name: it.name.as_str().into(),
            })
            .collect();
        Ok(Arena {
            tensors,
            bytes: total,
            unshared_bytes: unshared,
        })
    }
}

/// Placed temporaries.
#[derive(Debug)]
pub struct Arena {
    tensors: Vec<Tensor>,
    /// Device bytes of the arena.
    pub bytes: u64,
    /// What the same temporaries would take without liveness sharing.
    pub unshared_bytes: u64,
}

impl Arena {
    pub fn get(&self, t: Temp) -> &Tensor {
        &self.tensors[t.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn overlap(a: (u64, u64), b: (u64, u64)) -> bool {
        a.0 < b.1 && b.0 < a.1
    }

    /// Guards the placement invariant: temporaries live at the same time
    /// never share bytes, and disjoint lifetimes do reuse memory.
    #[test]
    fn placement_respects_liveness() {
        let mut b = ArenaBuilder::new();
        let sizes = [1000usize, 64, 5000, 300, 5000, 7, 2048];
        let lives = [(0, 3), (1, 2), (2, 5), (4, 6), (6, 9), (0, 9), (7, 8)];
        for (i, (&n, &(f, l))) in sizes.iter().zip(&lives).enumerate() {
            b.declare(&format!("t{i}"), &[n], Dtype::F32, f, l);
        }
        let (off, total) = b.place();
        for i in 0..sizes.len() {
            for j in 0..i {
                let live = lives[i].0 <= lives[j].1 && lives[j].0 <= lives[i].1;
                let ri = (off[i], off[i] + 4 * sizes[i] as u64);
                let rj = (off[j], off[j] + 4 * sizes[j] as u64);
                assert!(
                    !(live && overlap(ri, rj)),
                    "t{i} and t{j} overlap while both live"
                );
            }
            assert_eq!(off[i] % ALIGN, 0);
        }
        assert!(
            total < b.unshared_bytes(),
            "no reuse: {total} >= {}",
            b.unshared_bytes()
        );
    }
}
