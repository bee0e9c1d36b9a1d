//! Video latents to patch tokens and back (SPEC section 4, "Video tokens"
//! and "Heads").
//!
//! - [`patchify_gpu`]: latent `[B, C, F, H, W]` f32 -> token rows
//!   `[B * T, C * pt * ph * pw]`, `T = (F / pt)(H / ph)(W / pw)`, tokens of a
//!   sample ordered (f, row, col) row-major, features (c, p, q, r) to match
//!   `patch_embedding.weight [dim, C, pt, ph, pw]`. Rows are written through
//!   a [`RowMap`], so the future-frame tokens of each sample can land after
//!   its condition tokens in the video stream (or the patch-embedding GEMM's
//!   input can be a compact scratch).
//! - [`unpatchify_gpu`]: head output rows `[B * T, pt * ph * pw * C]` laid
//!   out (p, q, r, c) with c fastest, read through a [`RowMap`] ->
//!   `latent[b, c, f * pt + p, row * ph + q, col * pw + r]`.
//!
//! Both are pure data movement and exact.

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, RowMap, Tensor};
use crate::tolerance::Tolerance;

/// Exact: both kernels only move f32 values.
pub const TOLERANCE: Tolerance = Tolerance::new(0.0, 0.0);

/// Threads per workgroup (one thread per output element).
///
/// Passed to `shaders/patch.wgsl` as its `WG` override (every entry point
/// has `@workgroup_size(WG, 1, 1)`); the grid is sized by it.
pub const WG: u32 = 64;

/// Sizes of a latent and its patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatchGeometry {
    pub batch: usize,
    pub chans: usize,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// `[pt, ph, pw]`.
    pub patch: [usize; 3],
}

impl PatchGeometry {
    /// Tokens per sample, `(F / pt)(H / ph)(W / pw)`.
    pub fn tokens_per_sample(&self) -> usize {
        (self.frames / self.patch[0]) * (self.height / self.patch[1]) * (self.width / self.patch[2])
    }

    /// Features per token, `C * pt * ph * pw`.
    pub fn features(&self) -> usize {
        self.chans * self.patch.iter().product::<usize>()
    }

    /// Elements of the latent.
    pub fn latent_len(&self) -> usize {
        self.batch * self.chans * self.frames * self.height * self.width
    }

    fn check(&self, k_: &str) -> Result<()> {
        let dims = [self.batch, self.chans, self.frames, self.height, self.width];
        if dims.contains(&0) || self.patch.contains(&0) {
            return Err(Error::arg(
                k_,
                "geometry",
                format!("every size must be > 0: {self:?}"),
            ));
        }
        for (name, d, p) in [
            ("frames", self.frames, self.patch[0]),
            ("height", self.height, self.patch[1]),
            ("width", self.width, self.patch[2]),
        ] {
            if d % p != 0 {
                return Err(Error::arg(
                    k_,
                    format!("geometry.{name}"),
                    format!("{d} is not a multiple of the patch size {p}"),
                ));
            }
        }
        Ok(())
    }
}

/// Everything a patchify launch needs.
#[derive(Debug, Clone, Copy)]
pub struct PatchifyArgs<'a> {
    pub label: &'a str,
    /// `[B, C, F, H, W]` f32.
    pub latent: &'a Tensor,
    pub geometry: PatchGeometry,
    /// f32 token rows, `B * T` logical rows of `C * pt * ph * pw`.
    pub tokens: &'a Tensor,
    pub token_rows: RowMap,
}

/// Everything an unpatchify launch needs.
#[derive(Debug, Clone, Copy)]
pub struct UnpatchifyArgs<'a> {
    pub label: &'a str,
    /// f32 head output rows, `B * T` logical rows of `pt * ph * pw * C`.
    pub tokens: &'a Tensor,
    pub token_rows: RowMap,
    pub geometry: PatchGeometry,
    /// `[B, C, F, H, W]` f32 output.
    pub latent: &'a Tensor,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    chans: u32,
    frames: u32,
    height: u32,
    width: u32,
    pt: u32,
    ph: u32,
    pw: u32,
    n: u32,
    lat_off: u32,
    tok: [u32; 4],
    _pad: [u32; 2],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

fn check_latent(k_: &str, t: &Tensor, g: &PatchGeometry) -> Result<()> {
    t.expect_dtype(k_, "latent", &[Dtype::F32])?;
    let want = [g.batch, g.chans, g.frames, g.height, g.width];
    if t.shape.len() == 5 && t.shape != want {
        return Err(Error::shape(k_, "latent", format!("{want:?}"), &t.shape));
    }
    t.expect_len(k_, "latent", g.latent_len())
}

fn params(k_: &str, g: &PatchGeometry, n: usize, lat_off: u32, tok: [u32; 4]) -> Result<Params> {
    Ok(Params {
        batch: u32_of(k_, "geometry.batch", g.batch)?,
        chans: u32_of(k_, "geometry.chans", g.chans)?,
        frames: u32_of(k_, "geometry.frames", g.frames)?,
        height: u32_of(k_, "geometry.height", g.height)?,
        width: u32_of(k_, "geometry.width", g.width)?,
        pt: u32_of(k_, "geometry.patch", g.patch[0])?,
        ph: u32_of(k_, "geometry.patch", g.patch[1])?,
        pw: u32_of(k_, "geometry.patch", g.patch[2])?,
        n: u32_of(k_, "elements", n)?,
        lat_off,
        tok,
        _pad: [0; 2],
    })
}

fn launch(
    gpu: &dyn Gpu,
    kernel: &'static str,
    label: &str,
    k_: &str,
    n: usize,
    p: &Params,
    bindings: Vec<(u32, wgpu::BindingResource<'_>)>,
) -> Result<Dispatch> {
    let label = format!("{kernel}:{label}");
    let groups = gpu::grid(gpu, k_, "elements", n.div_ceil(WG as usize))?;
    let ub = gpu::uniform(gpu, &label, p);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Other,
            key: PipelineKey::new(&shaders::PATCH, kernel).with("WG", WG),
            workgroups: groups,
            flops: 0,
            weight_bytes: 0,
            params: Some(ub),
            bindings,
        },
    )
}

/// Validate arguments and build the patchify dispatch.
pub fn patchify_gpu(gpu: &dyn Gpu, a: &PatchifyArgs<'_>) -> Result<Dispatch> {
    let kname = format!("patchify `{}`", a.label);
    let k_ = kname.as_str();
    let g = &a.geometry;
    g.check(k_)?;
    check_latent(k_, a.latent, g)?;
    a.tokens.expect_dtype(k_, "tokens", &[Dtype::F32])?;
    let rows = g.batch * g.tokens_per_sample();
    a.token_rows
        .check(k_, "token_rows", "tokens", a.tokens, rows, g.features())?;
    gpu::check_no_alias(k_, &[("tokens", a.tokens)], &[("latent", a.latent)])?;
    let lb = bind_storage(gpu, k_, "latent", a.latent)?;
    let tb = bind_storage(gpu, k_, "tokens", a.tokens)?;
    let n = rows * g.features();
    let p = params(
        k_,
        g,
        n,
        lb.elem_offset,
        a.token_rows.words(k_, "token_rows", tb.elem_offset)?,
    )?;
    launch(
        gpu,
        "patchify",
        a.label,
        k_,
        n,
        &p,
        vec![(1, lb.resource()), (2, tb.resource())],
    )
}

/// Validate arguments and build the unpatchify dispatch.
pub fn unpatchify_gpu(gpu: &dyn Gpu, a: &UnpatchifyArgs<'_>) -> Result<Dispatch> {
    let kname = format!("unpatchify `{}`", a.label);
    let k_ = kname.as_str();
    let g = &a.geometry;
    g.check(k_)?;
    check_latent(k_, a.latent, g)?;
    a.tokens.expect_dtype(k_, "tokens", &[Dtype::F32])?;
    let rows = g.batch * g.tokens_per_sample();
    a.token_rows
        .check(k_, "token_rows", "tokens", a.tokens, rows, g.features())?;
    gpu::check_no_alias(k_, &[("latent", a.latent)], &[("tokens", a.tokens)])?;
    let tb = bind_storage(gpu, k_, "tokens", a.tokens)?;
    let lb = bind_storage(gpu, k_, "latent", a.latent)?;
    let n = g.latent_len();
    let p = params(
        k_,
        g,
        n,
        lb.elem_offset,
        a.token_rows.words(k_, "token_rows", tb.elem_offset)?,
    )?;
    launch(
        gpu,
        "unpatchify",
        a.label,
        k_,
        n,
        &p,
        vec![(3, tb.resource()), (4, lb.resource())],
    )
}

/// Latent element of `(b, c, frame, y, x)` in a dense `[B, C, F, H, W]` latent.
fn lat_index(g: &PatchGeometry, b: usize, c: usize, f: usize, y: usize, x: usize) -> usize {
    (((b * g.chans + c) * g.frames + f) * g.height + y) * g.width + x
}

/// Plain CPU reference of [`patchify_gpu`], written loop by loop from the
/// definition.
pub fn patchify_cpu(latent: &[f32], g: &PatchGeometry, tokens: &mut [f32], rows: RowMap) {
    let [pt, ph, pw] = g.patch;
    let (fp, hp, wp) = (g.frames / pt, g.height / ph, g.width / pw);
    let t_per = g.tokens_per_sample();
    for b in 0..g.batch {
        for f in 0..fp {
            for i in 0..hp {
                for j in 0..wp {
                    let t = (f * hp + i) * wp + j;
                    let base = rows.phys(b * t_per + t) * rows.ld;
                    let mut k = 0;
                    for c in 0..g.chans {
                        for p in 0..pt {
                            for q in 0..ph {
                                for r in 0..pw {
                                    tokens[base + k] = latent
                                        [lat_index(g, b, c, f * pt + p, i * ph + q, j * pw + r)];
                                    k += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Plain CPU reference of [`unpatchify_gpu`].
pub fn unpatchify_cpu(tokens: &[f32], rows: RowMap, g: &PatchGeometry, latent: &mut [f32]) {
    let [pt, ph, pw] = g.patch;
    let (fp, hp, wp) = (g.frames / pt, g.height / ph, g.width / pw);
    let t_per = g.tokens_per_sample();
    for b in 0..g.batch {
        for f in 0..fp {
            for i in 0..hp {
                for j in 0..wp {
                    let t = (f * hp + i) * wp + j;
                    let base = rows.phys(b * t_per + t) * rows.ld;
                    let mut k = 0;
                    for p in 0..pt {
                        for q in 0..ph {
                            for r in 0..pw {
                                for c in 0..g.chans {
                                    latent
                                        [lat_index(g, b, c, f * pt + p, i * ph + q, j * pw + r)] =
                                        tokens[base + k];
                                    k += 1;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
