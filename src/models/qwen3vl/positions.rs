//! The position tables of Qwen3-VL that the CPU reference and the GPU path
//! share: patch coordinates, the bilinear position-embedding taps, the
//! vision and text rotary tables, attention segments and the 3D text
//! positions (`get_rope_index`).
//!
//! Conventions (transformers 5.x `modeling_qwen3_vl.py`, `vision_utils.py`):
//!
//! - An image's grid `[t, h, w]` counts patches (`image_grid_thw`); its
//!   `t * h * w` patch rows come in **merge-block order**: frame, block row,
//!   block column, then the `m x m` patches of the block row-major, so that
//!   `m * m` consecutive rows are one merged token.
//! - Rotary tables are `[rows, head_dim / 2, 2]` f32 pairs `(cos, sin)` of
//!   angles formed in f64 from frequencies rounded to f32 as transformers
//!   forms them (`1 / theta^(2j / dim)` in float32); a head `x` of width `d`
//!   is rotated half against half (`rotate_half`):
//!   `out[i] = x[i] cos_i - x[i + d/2] sin_i`,
//!   `out[i + d/2] = x[i + d/2] cos_i + x[i] sin_i` for `i < d/2`.

use std::ops::Range;

use super::config::{Qwen3VlConfig, VisionConfig};
use crate::models::ewam::bounds::MAX_ELEMENTS;
use crate::{Error, Result};

/// One image's patch grid `[t, h, w]` (`image_grid_thw` row).
pub type Grid = [usize; 3];

/// Largest grid side accepted (patches).
pub const MAX_GRID_SIDE: usize = 1 << 12;

fn grid_err(message: String) -> Error {
    Error::arg("qwen3vl vision", "image_grid_thw", message)
}

/// Check `grids` against the vision config (every side positive, `h` and `w`
/// multiples of the merge size, within [`MAX_GRID_SIDE`]) and return the
/// total patch count `sum t*h*w`.
pub fn check_grids(cfg: &VisionConfig, grids: &[Grid]) -> Result<usize> {
    let m = cfg.spatial_merge_size;
    let mut total = 0usize;
    for (i, &[t, h, w]) in grids.iter().enumerate() {
        if t == 0 || h == 0 || w == 0 || t > MAX_GRID_SIDE || h > MAX_GRID_SIDE || w > MAX_GRID_SIDE
        {
            return Err(grid_err(format!(
                "image {i}: grid [{t}, {h}, {w}] needs every side in 1..={MAX_GRID_SIDE}"
            )));
        }
        if h % m != 0 || w % m != 0 {
            return Err(grid_err(format!(
                "image {i}: grid [{t}, {h}, {w}] has h or w not a multiple of \
                 spatial_merge_size = {m}"
            )));
        }
        total += t * h * w;
        if total as u64 > MAX_ELEMENTS / cfg.hidden_size.max(1) as u64 {
            return Err(grid_err(format!(
                "{total} patches (through image {i}) times hidden_size {} exceed {MAX_ELEMENTS} \
                 elements",
                cfg.hidden_size
            )));
        }
    }
    Ok(total)
}

/// Merged tokens of one image, `t * (h/m) * (w/m)`.
pub fn merged_tokens(grid: Grid, merge: usize) -> usize {
    grid[0] * (grid[1] / merge) * (grid[2] / merge)
}

/// `(row, col)` of every patch, in merge-block order, image after image
/// (the rows repeat for each of an image's `t` frames):
/// `get_vision_position_ids`, the vision rotary's positions.
pub fn patch_positions(grids: &[Grid], merge: usize) -> Vec<[u32; 2]> {
    let mut out = Vec::new();
    for &[t, h, w] in grids {
        for _ in 0..t {
            for br in 0..h / merge {
                for bc in 0..w / merge {
                    for ir in 0..merge {
                        for ic in 0..merge {
                            out.push([(br * merge + ir) as u32, (bc * merge + ic) as u32]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// The bilinear resampling of the learned `S x S` position table to one
/// patch: four rows of `pos_embed` and their weights.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Taps {
    /// Rows of `pos_embed`: `(r0, c0), (r0, c1), (r1, c0), (r1, c1)` as `r * S + c`.
    pub index: [u32; 4],
    /// Matching weights (products of the per-axis weights), summing to 1.
    pub weight: [f32; 4],
}

/// Per-axis taps of `F.interpolate(mode="bilinear", align_corners=True)`
/// (`_interpolation_axis_taps_weights`, in float32 as there): source
/// coordinate `src = i * (S - 1) / max(n - 1, 1)`, taps `floor(src)` and
/// `floor(src) + 1` clamped to `S - 1`, weights `1 - |src - tap|` clamped at 0.
fn axis_taps(i: usize, n: usize, side: usize) -> ([u32; 2], [f32; 2]) {
    let src = (i as f32 * (side - 1) as f32) / (n.max(2) - 1) as f32;
    let floor = src.floor();
    let mut taps = [0u32; 2];
    let mut weights = [0f32; 2];
    for o in 0..2 {
        taps[o] = ((floor as usize) + o).min(side - 1) as u32;
        let distance = (src - floor - o as f32).abs();
        weights[o] = (1.0 - distance).max(0.0);
    }
    (taps, weights)
}

/// The four position-embedding taps of every patch, in merge-block order
/// (`get_vision_interpolation_indices_and_weights`, bilinear,
/// `align_corners=True`); `side` = S.
pub fn pos_embed_taps(grids: &[Grid], side: usize, merge: usize) -> Vec<Taps> {
    let mut out = Vec::new();
    for &[t, h, w] in grids {
        let rc = patch_positions(&[[1, h, w]], merge);
        for _ in 0..t {
            for &[r, c] in &rc {
                let (ht, hw) = axis_taps(r as usize, h, side);
                let (wt, ww) = axis_taps(c as usize, w, side);
                let s = side as u32;
                out.push(Taps {
                    index: [
                        ht[0] * s + wt[0],
                        ht[0] * s + wt[1],
                        ht[1] * s + wt[0],
                        ht[1] * s + wt[1],
                    ],
                    weight: [hw[0] * ww[0], hw[0] * ww[1], hw[1] * ww[0], hw[1] * ww[1]],
                });
            }
        }
    }
    out
}

/// Row ranges of the vision attention segments (`cu_seqlens`): one per
/// frame of each image (`h * w` patches), attention never crossing them.
pub fn vision_segments(grids: &[Grid]) -> Vec<Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for &[t, h, w] in grids {
        for _ in 0..t {
            out.push(start..start + h * w);
            start += h * w;
        }
    }
    out
}

/// `1 / theta^(2j / dim)` for `j < dim / 2`, each rounded as float32
/// computes it (exponent, power and reciprocal in f32), returned as f64.
pub fn inv_freq(dim: usize, theta: f64) -> Vec<f64> {
    (0..dim / 2)
        .map(|j| {
            let e = (2 * j) as f32 / dim as f32;
            let p = (theta as f32 as f64).powf(e as f64) as f32;
            (1.0f32 / p) as f64
        })
        .collect()
}

/// Vision rotary angles `[n, head_dim / 2]`: with `f = inv_freq(head_dim / 2,
/// theta)` (`head_dim / 4` frequencies), row `(r, c)` is
/// `[r f_0 .. r f_{hd/4-1}, c f_0 .. c f_{hd/4-1}]` (`Qwen3VLVisionRotaryEmbedding`).
pub fn vision_rope_angles(rc: &[[u32; 2]], head_dim: usize, theta: f64) -> Vec<f64> {
    let f = inv_freq(head_dim / 2, theta);
    let mut out = Vec::with_capacity(rc.len() * head_dim / 2);
    for &[r, c] in rc {
        out.extend(f.iter().map(|&fj| r as f64 * fj));
        out.extend(f.iter().map(|&fj| c as f64 * fj));
    }
    out
}

/// The position axis (0 = t, 1 = h, 2 = w) of text rotary frequency `i`
/// under interleaved mRoPE: h when `i % 3 == 1 && i < 3 * section[1]`, w when
/// `i % 3 == 2 && i < 3 * section[2]`, else t.
pub fn mrope_axis(i: usize, section: [usize; 3]) -> usize {
    if i % 3 == 1 && i < 3 * section[1] {
        1
    } else if i % 3 == 2 && i < 3 * section[2] {
        2
    } else {
        0
    }
}

/// Text rotary angles `[n, head_dim / 2]`: frequency `i` of token `p` is
/// `pos[p][mrope_axis(i)] * inv_freq(head_dim, theta)[i]`
/// (`Qwen3VLTextRotaryEmbedding`).
pub fn mrope_angles(
    pos: &[[i64; 3]],
    head_dim: usize,
    theta: f64,
    section: [usize; 3],
) -> Vec<f64> {
    let f = inv_freq(head_dim, theta);
    let axes: Vec<usize> = (0..head_dim / 2).map(|i| mrope_axis(i, section)).collect();
    let mut out = Vec::with_capacity(pos.len() * head_dim / 2);
    for p in pos {
        out.extend(f.iter().zip(&axes).map(|(&fi, &a)| p[a] as f64 * fi));
    }
    out
}

/// `(cos, sin)` pairs of `angles`, as f32: `[rows, half, 2]` for `[rows, half]`.
pub fn cos_sin(angles: &[f64]) -> Vec<f32> {
    angles
        .iter()
        .flat_map(|&a| [a.cos() as f32, a.sin() as f32])
        .collect()
}

/// Rotate one head `x` (width `d = 2 * table.len() / 2`) half against half
/// by a `[d/2, 2]` row of a [`cos_sin`] table (arithmetic in f64).
pub fn rotate_half(x: &mut [f32], table: &[f32]) {
    let half = x.len() / 2;
    for i in 0..half {
        let (c, s) = (table[2 * i] as f64, table[2 * i + 1] as f64);
        let (a, b) = (x[i] as f64, x[i + half] as f64);
        x[i] = (a * c - b * s) as f32;
        x[i + half] = (b * c + a * s) as f32;
    }
}

/// Positions of the `<|image_pad|>` tokens in `ids` (where image features go).
pub fn image_token_positions(ids: &[u32], image_token_id: u32) -> Vec<usize> {
    (0..ids.len())
        .filter(|&i| ids[i] == image_token_id)
        .collect()
}

fn ids_err(message: String) -> Error {
    Error::arg("qwen3vl positions", "ids", message)
}

/// 3D positions `(t, h, w)` of every token (`get_rope_index` for one
/// sequence of images and text): a text token has `t = h = w =` a running
/// index; each maximal run of `<|image_pad|>` tokens is the next image, whose
/// token `(f, r, c)` over the merged grid `(t, h/m, w/m)` gets
/// `(s + f, s + r, s + c)` with `s` the running index at the run; after it
/// the index continues at the run's largest position + 1. Errors: a run whose
/// length differs from its image's merged token count, more or fewer runs
/// than `grids`, a `<|video_pad|>` token (videos are not supported).
pub fn rope_index(ids: &[u32], grids: &[Grid], cfg: &Qwen3VlConfig) -> Result<Vec<[i64; 3]>> {
    let m = cfg.vision.spatial_merge_size;
    let image = cfg.image_token_id;
    let mut out = Vec::with_capacity(ids.len());
    let (mut cur, mut i, mut g) = (0i64, 0usize, 0usize);
    while i < ids.len() {
        if ids[i] == cfg.video_token_id {
            return Err(ids_err(format!(
                "token {i} is <|video_pad|> ({}): videos are not supported",
                cfg.video_token_id
            )));
        }
        if ids[i] != image {
            out.push([cur; 3]);
            cur += 1;
            i += 1;
            continue;
        }
        let run = ids[i..].iter().take_while(|&&t| t == image).count();
        let Some(&[t, h, w]) = grids.get(g) else {
            return Err(ids_err(format!(
                "image-token run {g} at token {i} has no image (only {} grids)",
                grids.len()
            )));
        };
        let (gh, gw) = (h / m, w / m);
        if run != t * gh * gw {
            return Err(ids_err(format!(
                "image-token run {g} at token {i} has {run} tokens, but image {g}'s grid \
                 [{t}, {h}, {w}] merges into {}",
                t * gh * gw
            )));
        }
        for f in 0..t {
            for r in 0..gh {
                for c in 0..gw {
                    out.push([cur + f as i64, cur + r as i64, cur + c as i64]);
                }
            }
        }
        cur += t.max(gh).max(gw) as i64;
        i += run;
        g += 1;
    }
    if g != grids.len() {
        return Err(ids_err(format!(
            "{g} image-token runs for {} images",
            grids.len()
        )));
    }
    Ok(out)
}
