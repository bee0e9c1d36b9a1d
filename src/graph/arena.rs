//! Intermediate buffers placed by liveness.
//!
//! The recorder knows, from the ops that name each temporary, the interval
//! of op positions in which it is live (`first..=last`, see
//! [`super::resolve`]). [`ArenaBuilder::build`] colours the interval graph
//! greedily (in order of first use, each temporary takes a free buffer
//! whose size is closest to its own): a buffer holds at most one live
//! temporary at a time, so temporaries never live together share memory.
//! Whole buffers, not ranges, are shared because wgpu tracks read-only and
//! read-write use per buffer: an op reading one temporary and writing another
//! (both live) must see two buffers. Buffers are sized by their largest
//! temporary. The result is a set of [`Tensor`] views created once; bind
//! groups built on them stay valid for the plan's lifetime.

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
}

/// Live interval of a temporary: op indices `first..=last`, or `None` for a
/// temporary no op touches (it gets no memory of its own).
pub type Live = Option<(usize, usize)>;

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

    /// Declare a temporary.
    pub fn declare(&mut self, name: &str, shape: &[usize], dtype: Dtype) -> Temp {
        let n: usize = shape.iter().product();
        self.items.push(Item {
            name: name.into(),
            shape: shape.to_vec(),
            dtype,
            bytes: dtype.bytes_for(n).max(4),
        });
        Temp(self.items.len() - 1)
    }

    /// The buffer (colour) of every item and the size of every buffer.
    fn place(&self, live: &[Live]) -> (Vec<usize>, Vec<u64>) {
        let mut order: Vec<usize> = (0..self.items.len())
            .filter(|&i| live[i].is_some())
            .collect();
        order.sort_by_key(|&i| (live[i].map_or(0, |l| l.0), i));
        let mut color = vec![usize::MAX; self.items.len()];
        let mut sizes: Vec<u64> = Vec::new();
        // Per colour, the last op index of its current occupant.
        let mut busy_until: Vec<usize> = Vec::new();
        for &i in &order {
            let it = &self.items[i];
            let (first, last) = live[i].expect("filtered to live items");
            let free = (0..sizes.len()).filter(|&c| busy_until[c] < first);
            // Closest size: prefer the smallest buffer that fits, else the largest.
            let pick = free.min_by_key(|&c| {
                let s = sizes[c];
                if s >= it.bytes {
                    (0, s - it.bytes)
                } else {
                    (1, it.bytes - s)
                }
            });
            let c = match pick {
                Some(c) => c,
                None => {
                    sizes.push(0);
                    busy_until.push(0);
                    sizes.len() - 1
                }
            };
            sizes[c] = sizes[c].max(it.bytes.div_ceil(ALIGN) * ALIGN);
            busy_until[c] = last;
            color[i] = c;
        }
        (color, sizes)
    }

    /// Bytes the temporaries would need without sharing.
    pub fn unshared_bytes(&self) -> u64 {
        self.items
            .iter()
            .map(|i| i.bytes.div_ceil(ALIGN) * ALIGN)
            .sum()
    }

    /// Allocate the buffers and their views, temporaries sharing buffers by
    /// their live intervals `live` (one per declared temporary).
    pub fn build(self, ctx: &Context, label: &str, live: &[Live]) -> Result<Arena> {
        if live.len() != self.items.len() {
            return Err(Error::Internal(format!(
                "{} live intervals for {} temporaries",
                live.len(),
                self.items.len()
            )));
        }
        let (color, mut sizes) = self.place(live);
        // Temporaries no op touches share one minimal buffer.
        let unused = sizes.len();
        sizes.push(ALIGN);
        let color: Vec<usize> = color
            .into_iter()
            .map(|c| if c == usize::MAX { unused } else { c })
            .collect();
        let max = ctx.limits().max_buffer_size;
        let mut buffers: Vec<Arc<wgpu::Buffer>> = Vec::new();
        for (c, &size) in sizes.iter().enumerate() {
            if size > max {
                return Err(Error::Limit {
                    kernel: format!("plan `{label}`"),
                    argument: format!("intermediate buffer {c}"),
                    limit: "max_buffer_size",
                    value: size,
                    max,
                });
            }
            let t = ctx.empty(&format!("{label}#{c}"), &[(size / 4) as usize], Dtype::F32)?;
            buffers.push(t.buffer.clone());
        }
        let unshared = self.unshared_bytes();
        let tensors = self
            .items
            .iter()
            .zip(&color)
            .map(|(it, &c)| Tensor {
                buffer: buffers[c].clone(),
                offset: 0,
                shape: it.shape.clone(),
                dtype: it.dtype,
                name: it.name.as_str().into(),
            })
            .collect();
        Ok(Arena {
            tensors,
            bytes: sizes.iter().sum(),
            unshared_bytes: unshared,
            buffers: sizes.len(),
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
    /// Number of physical buffers.
    pub buffers: usize,
}

impl Arena {
    pub fn get(&self, t: Temp) -> &Tensor {
        &self.tensors[t.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Guards the placement invariant: temporaries live at the same time
    /// never share a buffer, and disjoint lifetimes do reuse memory.
    #[test]
    fn placement_respects_liveness() {
        let mut b = ArenaBuilder::new();
        let sizes = [1000usize, 64, 5000, 300, 5000, 7, 2048, 99];
        let lives: [Live; 8] = [
            Some((0, 3)),
            Some((1, 2)),
            Some((2, 5)),
            Some((4, 6)),
            Some((6, 9)),
            Some((0, 9)),
            Some((7, 8)),
            None,
        ];
        for (i, &n) in sizes.iter().enumerate() {
            b.declare(&format!("t{i}"), &[n], Dtype::F32);
        }
        let (color, bufs) = b.place(&lives);
        for i in 0..sizes.len() {
            let Some((fi, li)) = lives[i] else {
                assert_eq!(color[i], usize::MAX, "an unused temporary got a buffer");
                continue;
            };
            for j in 0..i {
                let Some((fj, lj)) = lives[j] else { continue };
                let live = fi <= lj && fj <= li;
                assert!(
                    !(live && color[i] == color[j]),
                    "t{i} and t{j} share a buffer while both live"
                );
            }
            assert!(bufs[color[i]] >= 4 * sizes[i] as u64);
        }
        let total: u64 = bufs.iter().sum();
        assert!(
            total < b.unshared_bytes(),
            "no reuse: {total} >= {}",
            b.unshared_bytes()
        );
    }
}
