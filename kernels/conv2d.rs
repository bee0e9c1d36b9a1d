//! 2-D convolution of a batch of NCHW frames (the Wan2.2 VAE's single-frame
//! encoder and decoder convolutions) as an implicit GEMM.
//!
//! `y[f, co, oy, ox] (=|+=) b[co] + sum_{ci, ky, kx} W[co, ci, ky, kx] *
//! x[f, ci, oy s + ky - pt, ox s + kx - pl]`, x zero outside the frame, for
//! frames `f < F`: x f32 `[F, Cin, H, W]`, y f32 `[F, Cout, Ho, Wo]`, the
//! weight `[Cout, Cin, kh, kw]` stored f32, f16 or bf16, or one temporal tap
//! `t` of a causal 3-D weight `[Cout, Cin, kt, kh, kw]` (a 3x3x3 causal conv
//! on a single frame after its two zero frames of causal padding only meets
//! data through `weight[:, :, kt - 1]`, the default tap). The geometries
//! ([`Geometry`]):
//!
//! - [`Geometry::Same3x3`]: 3x3, padding 1, stride 1 (`Ho = H`, `Wo = W`);
//! - [`Geometry::Down3x3`]: `ZeroPad2d(0, 1, 0, 1)` then 3x3 stride 2 with no
//!   other padding (`Ho = (H - 2) / 2 + 1`, the Wan downsampler);
//! - [`Geometry::Pointwise`]: 1x1 (shortcuts, `quant_conv`).
//!
//! Implicit GEMM: `M = Cout`, `N = Ho*Wo`, `K = Cin*kh*kw`, the im2col
//! matrix of x read in place (`shaders/common/conv_io.wgsl`). Two kernels
//! ([`Variant`]): on GPUs workgroups tile (Cout, pixels) 64 x 64 for one
//! frame with K staged through workgroup memory 16 at a time
//! (`shaders/conv2d.wgsl`); on software adapters (llvmpipe), where every
//! load is a gather, 8 channels x 128 pixels per workgroup with the weights
//! handed to the lanes by subgroup broadcasts (`shaders/conv2d_subgroup.wgsl`,
//! as the GEMM does). With [`Conv2dArgs::residual`] the result is added onto
//! y (`y += conv(x)`, the residual block's skip).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Output tile of one workgroup of the tiled kernel: channels x pixels
/// (`BM`, `BN` of `shaders/conv2d.wgsl`).
pub const TILE: (usize, usize) = (64, 64);

/// Lanes per workgroup of the subgroup kernel (its `WG` override); a
/// workgroup covers [`SUBGROUP_ROWS`] channels and `2 * SUBGROUP_WG` pixels.
pub const SUBGROUP_WG: u32 = 64;

/// Output channels per workgroup of the subgroup kernel: must match `m0 =
/// wid.y * 8u` and the eight broadcast rows of `shaders/conv2d_subgroup.wgsl`.
pub const SUBGROUP_ROWS: usize = 8;

/// Which kernel runs the convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Software adapters with subgroups of at least 8 lanes: the subgroup
    /// kernel; everything else: the tiled one. `EWAM_CONV=tiled` or
    /// `EWAM_CONV=subgroup` overrides the choice.
    Auto,
    /// `shaders/conv2d.wgsl`: 64 x 64 workgroup-memory tiles.
    Tiled,
    /// `shaders/conv2d_subgroup.wgsl`: needs subgroups of at least 8 lanes.
    Subgroup,
}

/// The kernel [`Variant::Auto`] picks on this adapter.
pub fn auto_variant(gpu: &dyn Gpu) -> Variant {
    let forced = gpu::env_override("EWAM_CONV");
    let cpu = gpu.adapter_info().device_type == wgpu::DeviceType::Cpu;
    let sub_ok = gpu::subgroup_available(gpu);
    if sub_ok && (forced == Some("subgroup") || (cpu && forced != Some("tiled"))) {
        Variant::Subgroup
    } else {
        Variant::Tiled
    }
}

/// Tolerance of [`conv2d_gpu`] against [`conv2d_cpu`] (f64) for unit-scale
/// data (|x|, |W|, |b|, |y| <= 1) and `k = Cin*kh*kw` terms per output.
///
/// The shader sums the K products in f32 in a fixed order; the reference
/// sums in f64 and rounds once. Recursive summation errs by at most
/// `u sum_j |S_j|` (u = 2^-24, S_j the partial sums), and for products of
/// independent unit-scale data the partial sums wander like a random walk,
/// `|S_j| ~ sqrt(j) / 3`, with signs of the rounding errors random: the error
/// has standard deviation about `u sqrt(sum_j S_j^2) = u sqrt(k^2 / 18) ~
/// u k / 4.2`. Five standard deviations, `1.2 u k`, rounded up to `2 u k`
/// (0.3e-3 at k = 160 * 9 = 1440, 0.7e-3 at 640 * 9 = 5760), is the absolute
/// bound; the bias and residual additions add one rounding each of the
/// output (u |y|), which the relative bound `4 u sqrt(k)` plus 1e-6 covers.
/// A wrong tap, channel or pixel is off by a whole product, O(0.1..1).
pub fn tolerance(k: usize) -> Tolerance {
    let u = f32::EPSILON / 2.0;
    let k = k.max(1) as f32;
    Tolerance::new(4.0 * u * k.sqrt() + 1e-6, (2.0 * u * k).max(1e-6))
}

/// Kernel size, stride and padding of one of the supported convolutions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Geometry {
    /// 3x3, padding 1 on every side, stride 1.
    Same3x3,
    /// 3x3 stride 2 after `ZeroPad2d(0, 1, 0, 1)`: one zero column on the
    /// right and one zero row at the bottom, no left/top padding.
    Down3x3,
    /// 1x1, no padding.
    Pointwise,
}

impl Geometry {
    /// `(kh, kw, stride, pad_top, pad_bottom, pad_left, pad_right)`.
    pub fn dims(self) -> (usize, usize, usize, usize, usize, usize, usize) {
        match self {
            Geometry::Same3x3 => (3, 3, 1, 1, 1, 1, 1),
            Geometry::Down3x3 => (3, 3, 2, 0, 1, 0, 1),
            Geometry::Pointwise => (1, 1, 1, 0, 0, 0, 0),
        }
    }
    /// Output `(Ho, Wo)` of an `H x W` input, `None` when the padded input is
    /// smaller than the kernel.
    pub fn out_size(self, h: usize, w: usize) -> Option<(usize, usize)> {
        let (kh, kw, s, pt, pb, pl, pr) = self.dims();
        let (hp, wp) = (h + pt + pb, w + pl + pr);
        (h > 0 && w > 0 && hp >= kh && wp >= kw).then(|| ((hp - kh) / s + 1, (wp - kw) / s + 1))
    }
}

/// The sizes of one convolution: `frames` frames of `cin x h x w` into
/// `cout` channels, and which temporal tap of the weight is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    pub frames: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub geometry: Geometry,
    /// Temporal taps of the stored weight (1 for a 2-D `[Cout, Cin, kh, kw]`).
    pub kt: usize,
    /// The tap used, `< kt`.
    pub t: usize,
}

impl ConvShape {
    /// Output `(Ho, Wo)` (0 x 0 for a frame too small for the kernel).
    pub fn out_hw(&self) -> (usize, usize) {
        self.geometry.out_size(self.h, self.w).unwrap_or((0, 0))
    }
    /// Terms per output, `Cin * kh * kw`.
    pub fn k(&self) -> usize {
        let (kh, kw, ..) = self.geometry.dims();
        self.cin * kh * kw
    }
    /// Elements of x, `F * Cin * H * W`.
    pub fn x_len(&self) -> usize {
        self.frames * self.cin * self.h * self.w
    }
    /// Elements of y, `F * Cout * Ho * Wo`.
    pub fn y_len(&self) -> usize {
        let (ho, wo) = self.out_hw();
        self.frames * self.cout * ho * wo
    }
    /// Elements of the stored weight, `Cout * Cin * kt * kh * kw`.
    pub fn w_len(&self) -> usize {
        self.cout * self.k() * self.kt
    }
    /// Multiply-adds times two.
    pub fn flops(&self) -> u64 {
        2 * self.y_len() as u64 * self.k() as u64
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    pad_top: u32,
    pad_left: u32,
    k: u32,
    npix: u32,
    x_off: u32,
    y_off: u32,
    w_off: u32,
    w_cs: u32,
    w_is: u32,
    b_off: u32,
    x_fs: u32,
    y_fs: u32,
    _pad: [u32; 2],
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// One convolution launch.
#[derive(Debug, Clone, Copy)]
pub struct Conv2dArgs<'a> {
    pub label: &'a str,
    /// f32 `[F, Cin, H, W]` (at least `F*Cin*H*W` elements, dense).
    pub x: &'a Tensor,
    /// `[Cout, Cin, kh, kw]` or `[Cout, Cin, kt, kh, kw]`, f32, f16 or bf16.
    pub weight: &'a Tensor,
    /// `[Cout]`, f32, f16 or bf16.
    pub bias: Option<&'a Tensor>,
    /// f32 `[F, Cout, Ho, Wo]` (a buffer none of the inputs live in).
    pub y: &'a Tensor,
    pub shape: ConvShape,
    /// `y += conv(x)` instead of `y = conv(x)`.
    pub residual: bool,
    /// Which kernel ([`Variant::Auto`] by default).
    pub variant: Variant,
}

impl<'a> Conv2dArgs<'a> {
    /// A convolution of `frames` frames of `h x w` whose channel counts come
    /// from the weight's shape: `[Cout, Cin, kh, kw]`, or `[Cout, Cin, kt,
    /// kh, kw]` with the last tap `kt - 1` (the causal conv's single-frame
    /// tap; [`Conv2dArgs::tap`] picks another). A weight of another rank
    /// leaves the channels 0, which [`conv2d_gpu`] rejects by name.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        label: &'a str,
        x: &'a Tensor,
        weight: &'a Tensor,
        y: &'a Tensor,
        frames: usize,
        h: usize,
        w: usize,
        geometry: Geometry,
    ) -> Self {
        let s = &weight.shape;
        let (cout, cin, kt) = match s.len() {
            4 => (s[0], s[1], 1),
            5 => (s[0], s[1], s[2]),
            _ => (0, 0, 1),
        };
        Conv2dArgs {
            label,
            x,
            weight,
            bias: None,
            y,
            shape: ConvShape {
                frames,
                cin,
                h,
                w,
                cout,
                geometry,
                kt,
                t: kt.saturating_sub(1),
            },
            residual: false,
            variant: Variant::Auto,
        }
    }
    /// Use temporal tap `t` of a 3-D weight.
    pub fn tap(mut self, t: usize) -> Self {
        self.shape.t = t;
        self
    }
}

/// Checks of [`conv2d_gpu`]'s arguments.
fn check(k_: &str, a: &Conv2dArgs<'_>) -> Result<()> {
    let s = &a.shape;
    let (kh, kw, ..) = s.geometry.dims();
    let wdt = [Dtype::F32, Dtype::F16, Dtype::BF16];
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    a.weight.expect_dtype(k_, "weight", &wdt)?;
    let ws = &a.weight.shape;
    let spatial_ok = ws.len() >= 4 && ws[ws.len() - 2..] == [kh, kw];
    let kt_ok = (ws.len() == 4 && s.kt == 1) || (ws.len() == 5 && ws[2] == s.kt);
    if s.cout == 0 || s.cin == 0 || !spatial_ok || !kt_ok || ws[0] != s.cout || ws[1] != s.cin {
        return Err(Error::shape(
            k_,
            "weight",
            format!(
                "[{}, {}, {kh}, {kw}] or [{}, {}, kt, {kh}, {kw}] with Cout, Cin > 0",
                s.cout, s.cin, s.cout, s.cin
            ),
            ws,
        ));
    }
    if s.t >= s.kt {
        return Err(Error::arg(
            k_,
            "tap",
            format!(
                "tap {} is not below the weight's {} temporal taps",
                s.t, s.kt
            ),
        ));
    }
    if s.geometry.out_size(s.h, s.w).is_none() {
        return Err(Error::arg(
            k_,
            "x",
            format!(
                "a {} x {} frame is too small for {:?}",
                s.h, s.w, s.geometry
            ),
        ));
    }
    a.x.expect_len(k_, "x", s.x_len())?;
    a.y.expect_len(k_, "y", s.y_len())?;
    if let Some(b) = a.bias {
        b.expect_dtype(k_, "bias", &wdt)?;
        if b.numel() != s.cout {
            return Err(Error::shape(k_, "bias", format!("[{}]", s.cout), &b.shape));
        }
    }
    let mut read = vec![("x", a.x), ("weight", a.weight)];
    if let Some(b) = a.bias {
        read.push(("bias", b));
    }
    check_no_alias(k_, &[("y", a.y)], &read)
}

/// Validate arguments and build the convolution: one dispatch, workgroups
/// over (pixel tiles, channel tiles, frames).
pub fn conv2d_gpu(gpu: &dyn Gpu, a: &Conv2dArgs<'_>) -> Result<Dispatch> {
    let kname = format!("conv2d `{}`", a.label);
    let k_ = kname.as_str();
    check(k_, a)?;
    let s = &a.shape;
    let (kh, kw, stride, pt, _, pl, _) = s.geometry.dims();
    let (ho, wo) = s.out_hw();
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    let wb = bind_storage(gpu, k_, "weight", a.weight)?;
    let bb = a
        .bias
        .map(|b| bind_storage(gpu, k_, "bias", b))
        .transpose()?;
    u32_of(k_, "x", xb.elem_offset as usize + s.x_len())?;
    u32_of(k_, "y", yb.elem_offset as usize + s.y_len())?;
    u32_of(k_, "weight", wb.elem_offset as usize + s.w_len())?;
    let khw = kh * kw;
    let params = Params {
        cin: u32_of(k_, "Cin", s.cin)?,
        h: u32_of(k_, "H", s.h)?,
        w: u32_of(k_, "W", s.w)?,
        cout: u32_of(k_, "Cout", s.cout)?,
        ho: u32_of(k_, "Ho", ho)?,
        wo: u32_of(k_, "Wo", wo)?,
        pad_top: pt as u32,
        pad_left: pl as u32,
        k: u32_of(k_, "K", s.k())?,
        npix: u32_of(k_, "Ho * Wo", ho * wo)?,
        x_off: xb.elem_offset,
        y_off: yb.elem_offset,
        w_off: wb.elem_offset + (s.t * khw) as u32,
        w_cs: u32_of(k_, "weight", s.cin * s.kt * khw)?,
        w_is: (s.kt * khw) as u32,
        b_off: bb.as_ref().map_or(0, |b| b.elem_offset),
        x_fs: u32_of(k_, "x", s.cin * s.h * s.w)?,
        y_fs: u32_of(k_, "y", s.cout * ho * wo)?,
        _pad: [0; 2],
    };
    let variant = match a.variant {
        Variant::Auto => auto_variant(gpu),
        v => v,
    };
    if variant == Variant::Subgroup && !gpu::subgroup_available(gpu) {
        return Err(Error::MissingFeature {
            kernel: k_.to_string(),
            feature: "subgroups (at least 8 lanes)",
            adapter: gpu.adapter_info().name.clone(),
        });
    }
    let (key, groups) = match variant {
        Variant::Subgroup => (
            PipelineKey::new(&shaders::CONV2D_SUBGROUP, "conv2d_subgroup").with("WG", SUBGROUP_WG),
            [
                (ho * wo).div_ceil(2 * SUBGROUP_WG as usize),
                s.cout.div_ceil(SUBGROUP_ROWS),
            ],
        ),
        _ => (
            PipelineKey::new(&shaders::CONV2D, "conv2d"),
            [(ho * wo).div_ceil(TILE.1), s.cout.div_ceil(TILE.0)],
        ),
    };
    let key = key
        .with("KH", kh as u32)
        .with("KW", kw as u32)
        .with("S", stride as u32)
        .with("W_DT", a.weight.dtype.shader_code().unwrap_or(0))
        .with(
            "B_DT",
            a.bias.and_then(|b| b.dtype.shader_code()).unwrap_or(0),
        )
        .with("HAS_BIAS", a.bias.is_some() as u32)
        .with("ADD", a.residual as u32);
    let groups = [
        u32_of(k_, "pixel tiles", groups[0])?,
        u32_of(k_, "channel tiles", groups[1])?,
        u32_of(k_, "frames", s.frames)?,
    ];
    let label = format!("conv2d:{}", a.label);
    let ub = gpu::uniform(gpu, &label, &params);
    let dummy = gpu.dummy();
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Gemm,
            key,
            workgroups: groups,
            flops: s.flops(),
            weight_bytes: (s.cout * s.k() * a.weight.dtype.size()) as u64,
            params: Some(ub),
            bindings: vec![
                (1, xb.resource()),
                (2, wb.resource()),
                (3, gpu::resource_or(&bb, dummy)),
                (4, yb.resource()),
            ],
        },
    )
}

/// Plain CPU reference of [`conv2d_gpu`] (f64 accumulation, one rounding):
/// `weight` the whole dequantized stored weight (`Cout*Cin*kt*kh*kw`
/// elements), tap `s.t` used; with `residual` the result is added onto y.
pub fn conv2d_cpu(
    s: &ConvShape,
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    y: &mut [f32],
    residual: bool,
) {
    let (kh, kw, st, pt, _, pl, _) = s.geometry.dims();
    let (ho, wo) = s.out_hw();
    let (h, w) = (s.h as isize, s.w as isize);
    for f in 0..s.frames {
        let xf = &x[f * s.cin * s.h * s.w..];
        for co in 0..s.cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut acc = bias.map_or(0.0, |b| b[co] as f64);
                    for ci in 0..s.cin {
                        let wbase = ((co * s.cin + ci) * s.kt + s.t) * kh * kw;
                        for ky in 0..kh {
                            let iy = (oy * st + ky) as isize - pt as isize;
                            if iy < 0 || iy >= h {
                                continue;
                            }
                            for kx in 0..kw {
                                let ix = (ox * st + kx) as isize - pl as isize;
                                if ix < 0 || ix >= w {
                                    continue;
                                }
                                let xv = xf[(ci * s.h + iy as usize) * s.w + ix as usize];
                                acc += weight[wbase + ky * kw + kx] as f64 * xv as f64;
                            }
                        }
                    }
                    let d = ((f * s.cout + co) * ho + oy) * wo + ox;
                    y[d] = if residual {
                        (y[d] as f64 + acc) as f32
                    } else {
                        acc as f32
                    };
                }
            }
        }
    }
}
