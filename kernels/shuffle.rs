//! Spatial resampling and pixel shuffles of frame-major NCHW f32 frames
//! `[F, C, H, W]` (the Wan2.2 VAE's parameter-free layers, on the frames a
//! single-frame encode or a chunked decode sees), one thread per output
//! element (`shaders/shuffle.wgsl`):
//!
//! - [`Shuffle::Upsample2x`]: nearest 2x, `y[f, c, oy, ox] = x[f, c, oy / 2,
//!   ox / 2]` (`nn.Upsample(scale_factor=2, mode="nearest-exact")`: the two
//!   modes agree at an integer scale of 2).
//! - [`Shuffle::SpaceToChannel`]: `AvgDown3D(factor_t = ft, factor_s = 2)`
//!   on single frames: each frame is padded in time with `ft - 1` zero
//!   frames in front, 2x2 pixels and the `ft` time taps go to channels
//!   `j = (c ft + it) 4 + 2 ph + pw`, and groups of `G` consecutive channels
//!   are averaged: `y[f, o] = mean_{g < G} v[f, o G + g]` (for `ft = 2` every
//!   other group of the padded tap is 0). With `ft = 1`, `G = 1` and
//!   [`Order::WMajor`] (`j = 4 c + 2 pw + ph`) it is Wan's `patchify`.
//! - [`Shuffle::ChannelToSpace`]: `DupUp3D(factor_t = ft, factor_s = 2)`:
//!   channels repeated `R` times, then split into `ft` time taps and 2x2
//!   pixels the same way: `y[t ft + it - t0, o, 2h + ph, 2w + pw] = x[t,
//!   ((o ft + it) 4 + sub) / R, h, w]`, dropping the first `t0` output frames
//!   (`t0 = ft - 1` on diffusers' first chunk, else 0): `T ft - t0` output
//!   frames. With `ft = 1`, `R = 1` and [`Order::WMajor`] it is `unpatchify`.
//!
//! Any of them may clamp its outputs to `[lo, hi]` ([`ShuffleArgs::clamp`]:
//! the decoder's last unpatchify writes frames in [-1, 1]).

use crate::error::{Error, Result};
use crate::gpu::{self, bind_storage, check_no_alias, Dispatch, Family, Gpu, Launch, PipelineKey};
use crate::shaders;
use crate::tensor::{u32_of, Dtype, Tensor};
use crate::tolerance::Tolerance;

/// Threads per workgroup (one per output element): the `WG` override of
/// `shaders/shuffle.wgsl`.
pub const WG: u32 = 64;

/// Moves are exact. The averages of [`Shuffle::SpaceToChannel`] sum `G <=
/// 8` values in f32 and divide once: at most `G u` relative to the sum of
/// magnitudes (u = 2^-24; 4.8e-7 at G = 8) where torch's mean rounds its own
/// way, so 1e-6 relative with a 1e-7 absolute floor (values are O(1));
/// a wrong pixel or channel is off by O(1).
pub const TOLERANCE: Tolerance = Tolerance::new(1e-6, 1e-7);

/// Order of the 2x2 pixel taps inside a channel group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// `2 ph + pw` (row parity major): AvgDown3D, DupUp3D.
    HMajor,
    /// `2 pw + ph` (column parity major): Wan's patchify / unpatchify.
    WMajor,
}

/// Which resampling, with its factors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shuffle {
    Upsample2x,
    SpaceToChannel {
        ft: usize,
        group: usize,
        order: Order,
    },
    ChannelToSpace {
        ft: usize,
        repeats: usize,
        t0: usize,
        order: Order,
    },
}

impl Shuffle {
    /// `AvgDown3D(cin, cout, factor_t = ft, factor_s = 2)` on single frames.
    pub fn avg_down(cin: usize, cout: usize, ft: usize) -> Shuffle {
        // 0 (rejected by the launcher) when cout does not divide 4 cin ft.
        let n = cin * ft * 4;
        let group = if cout == 0 || n % cout != 0 {
            0
        } else {
            n / cout
        };
        Shuffle::SpaceToChannel {
            ft,
            group,
            order: Order::HMajor,
        }
    }
    /// `DupUp3D(cin, cout, factor_t = ft, factor_s = 2)`; `first_chunk`
    /// drops the first `ft - 1` output frames.
    pub fn dup_up(cin: usize, cout: usize, ft: usize, first_chunk: bool) -> Shuffle {
        // 0 (rejected by the launcher) when cin does not divide 4 cout ft.
        let n = cout * ft * 4;
        let repeats = if cin == 0 || n % cin != 0 { 0 } else { n / cin };
        let t0 = if first_chunk { ft.saturating_sub(1) } else { 0 };
        Shuffle::ChannelToSpace {
            ft,
            repeats,
            t0,
            order: Order::HMajor,
        }
    }
    /// Wan's 2x2 `patchify` (channel `4 c + 2 pw + ph`).
    pub fn patchify() -> Shuffle {
        Shuffle::SpaceToChannel {
            ft: 1,
            group: 1,
            order: Order::WMajor,
        }
    }
    /// Wan's 2x2 `unpatchify`.
    pub fn unpatchify() -> Shuffle {
        Shuffle::ChannelToSpace {
            ft: 1,
            repeats: 1,
            t0: 0,
            order: Order::WMajor,
        }
    }

    /// Output `[F', C', H', W']` of an input `[F, C, H, W]`, or why the
    /// factors do not fit it.
    pub fn out_dims(
        &self,
        f: usize,
        c: usize,
        h: usize,
        w: usize,
    ) -> std::result::Result<[usize; 4], String> {
        if f == 0 || c == 0 || h == 0 || w == 0 {
            return Err(format!("empty input [{f}, {c}, {h}, {w}]"));
        }
        match *self {
            Shuffle::Upsample2x => Ok([f, c, 2 * h, 2 * w]),
            Shuffle::SpaceToChannel { ft, group, .. } => {
                if h % 2 != 0 || w % 2 != 0 {
                    return Err(format!("{h} x {w} is not divisible by 2"));
                }
                if ft == 0 || group == 0 || (c * ft * 4) % group != 0 {
                    return Err(format!(
                        "{c} channels x {ft} taps x 4 is not a multiple of the group of {group}"
                    ));
                }
                Ok([f, c * ft * 4 / group, h / 2, w / 2])
            }
            Shuffle::ChannelToSpace {
                ft, repeats, t0, ..
            } => {
                if ft == 0 || repeats == 0 || (c * repeats) % (ft * 4) != 0 || t0 >= ft {
                    return Err(format!(
                        "{c} channels x {repeats} repeats is not a multiple of {ft} taps x 4, or t0 {t0} >= {ft}"
                    ));
                }
                Ok([f * ft - t0, c * repeats / (ft * 4), 2 * h, 2 * w])
            }
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default)]
struct Params {
    total: u32,
    cin: u32,
    hin: u32,
    win: u32,
    cout: u32,
    hout: u32,
    wout: u32,
    ft: u32,
    t0: u32,
    group: u32,
    wmajor: u32,
    x_off: u32,
    y_off: u32,
    clamp: u32,
    lo: f32,
    hi: f32,
}

/// `size_of` of [`Params`], for the layout check against the WGSL struct
/// ([`crate::layout::params_layouts`]).
pub(crate) const PARAMS_SIZE: usize = std::mem::size_of::<Params>();

/// One resampling of `frames` frames of `channels x h x w`.
#[derive(Debug, Clone, Copy)]
pub struct ShuffleArgs<'a> {
    pub label: &'a str,
    /// f32 `[F, C, H, W]`, dense.
    pub x: &'a Tensor,
    /// f32, [`Shuffle::out_dims`] of x, dense (another buffer).
    pub y: &'a Tensor,
    pub frames: usize,
    pub channels: usize,
    pub h: usize,
    pub w: usize,
    pub op: Shuffle,
    /// Clamp every output to `[lo, hi]` (the decoder's unpatchify into
    /// [-1, 1]); `None`: the values as moved.
    pub clamp: Option<(f32, f32)>,
}

/// Validate arguments and build the dispatch.
pub fn shuffle_gpu(gpu: &dyn Gpu, a: &ShuffleArgs<'_>) -> Result<Dispatch> {
    let kname = format!("shuffle `{}`", a.label);
    let k_ = kname.as_str();
    a.x.expect_dtype(k_, "x", &[Dtype::F32])?;
    a.y.expect_dtype(k_, "y", &[Dtype::F32])?;
    let [fo, co, ho, wo] =
        a.op.out_dims(a.frames, a.channels, a.h, a.w)
            .map_err(|m| Error::arg(k_, "op", format!("{:?}: {m}", a.op)))?;
    let nin = a.frames * a.channels * a.h * a.w;
    let total = fo * co * ho * wo;
    a.x.expect_len(k_, "x", nin)?;
    a.y.expect_len(k_, "y", total)?;
    check_no_alias(k_, &[("y", a.y)], &[("x", a.x)])?;
    let (lo, hi) = a.clamp.unwrap_or((f32::NEG_INFINITY, f32::INFINITY));
    if a.clamp.is_some() && !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(Error::arg(
            k_,
            "clamp",
            format!("[{lo}, {hi}] is not a finite range with lo <= hi"),
        ));
    }
    let xb = bind_storage(gpu, k_, "x", a.x)?;
    let yb = bind_storage(gpu, k_, "y", a.y)?;
    u32_of(k_, "x", xb.elem_offset as usize + nin)?;
    u32_of(k_, "y", yb.elem_offset as usize + total)?;
    let (entry, ft, t0, group, order) = match a.op {
        Shuffle::Upsample2x => ("upsample2x", 1, 0, 1, Order::HMajor),
        Shuffle::SpaceToChannel { ft, group, order } => ("space_to_channel", ft, 0, group, order),
        Shuffle::ChannelToSpace {
            ft,
            repeats,
            t0,
            order,
        } => ("channel_to_space", ft, t0, repeats, order),
    };
    let params = Params {
        total: u32_of(k_, "y", total)?,
        cin: a.channels as u32,
        hin: a.h as u32,
        win: a.w as u32,
        cout: co as u32,
        hout: ho as u32,
        wout: wo as u32,
        ft: u32_of(k_, "ft", ft)?,
        t0: t0 as u32,
        group: u32_of(k_, "group", group)?,
        wmajor: (order == Order::WMajor) as u32,
        x_off: xb.elem_offset,
        y_off: yb.elem_offset,
        clamp: a.clamp.is_some() as u32,
        lo: if a.clamp.is_some() { lo } else { 0.0 },
        hi: if a.clamp.is_some() { hi } else { 0.0 },
    };
    let label = format!("shuffle:{}", a.label);
    let groups = gpu::grid(gpu, k_, "y", total.div_ceil(WG as usize))?;
    let ub = gpu::uniform(gpu, &label, &params);
    gpu::build(
        gpu,
        Launch {
            label,
            family: Family::Other,
            key: PipelineKey::new(&shaders::SHUFFLE, entry).with("WG", WG),
            workgroups: groups,
            flops: total as u64 * group.max(1) as u64,
            weight_bytes: 0,
            params: Some(ub),
            bindings: vec![(1, xb.resource()), (2, yb.resource())],
        },
    )
}

/// Plain CPU reference of [`shuffle_gpu`], written as the PyTorch layers
/// are: a scatter of every (padded) input element to where the view /
/// permute chain puts it, then the group means (f64). Returns the output
/// (its dims from [`Shuffle::out_dims`]), or the reason it does not fit.
pub fn shuffle_cpu(
    op: Shuffle,
    x: &[f32],
    [f, c, h, w]: [usize; 4],
) -> std::result::Result<Vec<f32>, String> {
    let [fo, co, ho, wo] = op.out_dims(f, c, h, w)?;
    let mut y = vec![0.0f32; fo * co * ho * wo];
    let xi = |t: usize, ch: usize, r: usize, q: usize| x[((t * c + ch) * h + r) * w + q];
    let sub = |order: Order, ph: usize, pw: usize| match order {
        Order::HMajor => 2 * ph + pw,
        Order::WMajor => 2 * pw + ph,
    };
    match op {
        Shuffle::Upsample2x => {
            for (i, v) in y.iter_mut().enumerate() {
                let (q, r, rest) = (i % wo, (i / wo) % ho, i / (wo * ho));
                *v = xi(rest / c, rest % c, r / 2, q / 2);
            }
        }
        Shuffle::SpaceToChannel { ft, group, order } => {
            // The padded frame's taps: it < ft - 1 are zeros, it = ft - 1 is x.
            let mut sum = vec![0.0f64; y.len()];
            for t in 0..f {
                for ch in 0..c {
                    for r in 0..h {
                        for q in 0..w {
                            let j = (ch * ft + ft - 1) * 4 + sub(order, r % 2, q % 2);
                            let d = ((t * co + j / group) * ho + r / 2) * wo + q / 2;
                            sum[d] += xi(t, ch, r, q) as f64;
                        }
                    }
                }
            }
            for (v, s) in y.iter_mut().zip(sum) {
                *v = (s / group as f64) as f32;
            }
        }
        Shuffle::ChannelToSpace {
            ft,
            repeats,
            t0,
            order,
        } => {
            for t in 0..f {
                for j in 0..c * repeats {
                    let (o, it, s) = (j / (4 * ft), (j / 4) % ft, j % 4);
                    let (ph, pw) = match order {
                        Order::HMajor => (s / 2, s % 2),
                        Order::WMajor => (s % 2, s / 2),
                    };
                    debug_assert_eq!(sub(order, ph, pw), s);
                    if t * ft + it < t0 {
                        continue;
                    }
                    let fo_ = t * ft + it - t0;
                    for r in 0..h {
                        for q in 0..w {
                            let d = ((fo_ * co + o) * ho + 2 * r + ph) * wo + 2 * q + pw;
                            y[d] = xi(t, j / repeats, r, q);
                        }
                    }
                }
            }
        }
    }
    Ok(y)
}

/// [`shuffle_cpu`] with the outputs clamped to `[lo, hi]` when `clamp` is
/// given (the reference of [`ShuffleArgs::clamp`]).
pub fn shuffle_clamp_cpu(
    op: Shuffle,
    clamp: Option<(f32, f32)>,
    x: &[f32],
    dims: [usize; 4],
) -> std::result::Result<Vec<f32>, String> {
    let mut y = shuffle_cpu(op, x, dims)?;
    if let Some((lo, hi)) = clamp {
        for v in &mut y {
            *v = v.clamp(lo, hi);
        }
    }
    Ok(y)
}
