//! Upper bounds on every size a config or a command line can ask for, so
//! that an absurd value is a named error before anything is allocated (never
//! an allocation abort or a wrapped product).
//!
//! The bounds come from what any adapter could hold (docs/DECISIONS.md,
//! "Size bounds"):
//!
//! - [`MAX_ELEMENTS`] (2^32 - 1): the most elements of one tensor, host or
//!   device: the kernels address buffer elements with `u32` offsets;
//! - [`MAX_DEVICE_BYTES`] (2^40): the most bytes of one model's weights, more
//!   memory than any adapter has;
//! - [`MAX_DIM`] (2^16): every config size field; a tensor with two such
//!   dimensions is already over [`MAX_ELEMENTS`], and products of up to four
//!   bounded fields fit `u64`;
//! - [`MAX_BATCH`], [`MAX_VL_TOKENS`], [`MAX_TEXT_LEN`], [`MAX_STEPS`]: the
//!   call-shape flags; past them every model's buffers are over
//!   [`MAX_ELEMENTS`] anyway.
//!
//! Products are computed in `u64` with `checked_mul`; the checks of
//! [`check_fields`], [`check_products`] and [`check_shape`] name the dotted field or the flag.

use super::config::Config;
use crate::{Error, Result};

/// The most elements of one tensor (u32 element offsets in the kernels).
pub const MAX_ELEMENTS: u64 = u32::MAX as u64;
/// The most bytes of a model's weights (at 2 bytes per element, the smallest
/// stored dtype): over every adapter's memory.
pub const MAX_DEVICE_BYTES: u64 = 1 << 40;
/// The most of any config size field (widths, heads, layers, latent sizes,
/// frames, patch, chunk, registers, ...).
pub const MAX_DIM: usize = 1 << 16;
/// The most samples of one call (`--batch`, `--max-batch`).
pub const MAX_BATCH: usize = 1 << 16;
/// The most VL tokens per sample (`--vl-tokens`).
pub const MAX_VL_TOKENS: usize = 1 << 20;
/// The most text-context rows per sample (`--max-text-len`).
pub const MAX_TEXT_LEN: usize = 1 << 20;
/// The most flow steps of one call (`--steps`).
pub const MAX_STEPS: usize = 1 << 16;

/// The product of `factors`, `None` past `u64`.
fn product(factors: &[usize]) -> Option<u64> {
    factors
        .iter()
        .try_fold(1u64, |acc, &f| acc.checked_mul(f as u64))
}

/// Every bounded size field of `cfg` with its value, in validation order.
pub fn config_fields(cfg: &Config) -> Vec<(&'static str, usize)> {
    let (v, a, l) = (&cfg.video, &cfg.action, &cfg.vl);
    vec![
        ("layers", cfg.layers),
        ("heads", cfg.heads),
        ("head_dim", cfg.head_dim),
        ("video.dim", v.dim),
        ("video.ffn_dim", v.ffn_dim),
        ("video.latent_channels", v.latent_channels),
        ("video.patch", v.patch.iter().copied().max().unwrap_or(0)),
        ("video.cond_frames", v.cond_frames),
        ("video.future_frames", v.future_frames),
        ("video.latent_height", v.latent_height),
        ("video.latent_width", v.latent_width),
        ("video.freq_dim", v.freq_dim),
        ("video.text_dim", v.text_dim),
        ("action.dim", a.dim),
        ("action.ffn_dim", a.ffn_dim),
        ("action.action_dim", a.action_dim),
        ("action.chunk", a.chunk),
        ("action.state_dim", a.state_dim),
        ("action.registers", a.registers),
        ("action.freq_dim", a.freq_dim),
        ("action.phase_head_dim", a.phase_head_dim),
        ("vl.dim", l.dim),
        ("vl.source_layers", l.source_layers),
    ]
}

/// One product check: `what` (a tensor or width) is the product of the
/// labelled `factors` and must be at most `max`; a config error names
/// `field`.
struct Product<'a> {
    what: &'a str,
    field: &'a str,
    factors: Vec<(&'a str, usize)>,
    max: u64,
}

impl Product<'_> {
    fn check(&self, err: impl Fn(&str, String) -> Error) -> Result<()> {
        let values: Vec<usize> = self.factors.iter().map(|f| f.1).collect();
        let n = product(&values);
        if n.is_some_and(|n| n <= self.max) {
            return Ok(());
        }
        let named: Vec<String> = self
            .factors
            .iter()
            .map(|(f, v)| format!("{f} = {v}"))
            .collect();
        let total = n.map_or("more than 2^64".to_string(), |n| n.to_string());
        Err(err(
            self.field,
            format!(
                "{} is {} = {total}, over the bound {}",
                self.what,
                named.join(" x "),
                self.max
            ),
        ))
    }
}

/// Each size field of `cfg` at most [`MAX_DIM`] (checked first, so that
/// no later check multiplies unbounded values).
pub fn check_fields(cfg: &Config) -> Result<()> {
    for (field, value) in config_fields(cfg) {
        if value > MAX_DIM {
            return Err(Error::config(
                field,
                format!("{value} is over the bound {MAX_DIM} (2^16) of every size field"),
            ));
        }
    }
    Ok(())
}

/// The products of a config whose fields passed [`check_fields`] and are
/// positive: the widths, the largest weights (`[6 dim, dim]`; `[ffn_dim, dim]` is
/// then within the bound too) and one sample's latents and
/// activations within [`MAX_ELEMENTS`], the weights within
/// [`MAX_DEVICE_BYTES`].
pub fn check_products(cfg: &Config) -> Result<()> {
    let (v, a, l) = (&cfg.video, &cfg.action, &cfg.vl);
    let (dim, all) = (MAX_DIM as u64, MAX_ELEMENTS);
    let p = |what, field, factors, max| Product {
        what,
        field,
        factors,
        max,
    };
    let (tv, ta) = (
        ("video tokens", cfg.video_tokens()),
        ("action tokens", cfg.action_tokens()),
    );
    let (c, h, w) = (
        ("video.latent_channels", v.latent_channels),
        ("video.latent_height", v.latent_height),
        ("video.latent_width", v.latent_width),
    );
    let hd = [("heads", cfg.heads), ("head_dim", cfg.head_dim)];
    let [pt, ph, pw] = v.patch;
    let checks = [
        p(
            "the attention width heads x head_dim",
            "head_dim",
            hd.to_vec(),
            dim,
        ),
        p(
            "the patch features C x pt x ph x pw",
            "video.patch",
            vec![c, ("pt", pt), ("ph", ph), ("pw", pw)],
            dim,
        ),
        p(
            "video.time_projection.1.weight [6 dim, dim]",
            "video.dim",
            vec![("6 video.dim", 6 * v.dim), ("video.dim", v.dim)],
            all,
        ),
        p(
            "action.time_projection.1.weight [6 dim, dim]",
            "action.dim",
            vec![("6 action.dim", 6 * a.dim), ("action.dim", a.dim)],
            all,
        ),
        p(
            "video.text_embedding.0.weight [dim, text_dim]",
            "video.text_dim",
            vec![("video.dim", v.dim), ("video.text_dim", v.text_dim)],
            all,
        ),
        p(
            "vl.blocks.*.self_attn.q.weight [hd, vl.dim]",
            "vl.dim",
            vec![hd[0], hd[1], ("vl.dim", l.dim)],
            all,
        ),
        p(
            "one sample's video.cond_latent [C, cond_frames, H, W]",
            "video.cond_frames",
            vec![c, ("video.cond_frames", v.cond_frames), h, w],
            all,
        ),
        p(
            "one sample's video.noise [C, future_frames, H, W]",
            "video.future_frames",
            vec![c, ("video.future_frames", v.future_frames), h, w],
            all,
        ),
        p(
            "one sample's video FFN rows [video tokens, ffn_dim]",
            "video.ffn_dim",
            vec![tv, ("video.ffn_dim", v.ffn_dim)],
            all,
        ),
        p(
            "one sample's action FFN rows [action tokens, ffn_dim]",
            "action.ffn_dim",
            vec![ta, ("action.ffn_dim", a.ffn_dim)],
            all,
        ),
    ];
    for c in &checks {
        c.check(|f, m| Error::config(f, m))?;
    }
    check_weight_bytes(cfg)
}

/// The weights of all `layers` blocks, at 2 bytes per element, within
/// [`MAX_DEVICE_BYTES`] (every single tensor was bounded before).
fn check_weight_bytes(cfg: &Config) -> Result<()> {
    let mut total: u64 = 0;
    for t in super::schema(cfg) {
        let n = product(&t.shape).unwrap_or(u64::MAX);
        total = total.saturating_add(n.saturating_mul(2));
    }
    if total > MAX_DEVICE_BYTES {
        return Err(Error::config(
            "layers",
            format!(
                "{} blocks of these widths hold {total} bytes of weights even at 2 bytes per element, over the bound {MAX_DEVICE_BYTES} (2^40) of any adapter's memory",
                cfg.layers
            ),
        ));
    }
    Ok(())
}

/// A call shape and the names its sizes have for the caller (command-line
/// flags, or a plan's fields).
#[derive(Debug, Clone, Copy)]
pub struct Shape<'a> {
    pub batch: (&'a str, usize),
    pub vl_tokens: (&'a str, usize),
    pub text_len: (&'a str, usize),
    pub steps: (&'a str, usize),
}

/// Upper bounds of one call's shape on a valid `cfg`: each size within its
/// flag bound, then every buffer whose size the batch, VL tokens, text rows
/// or steps scale within [`MAX_ELEMENTS`]. Errors are [`Error::Argument`]
/// of `context` naming the flag (the flags, for a product of several).
pub fn check_shape(cfg: &Config, context: &str, s: &Shape) -> Result<()> {
    let flags = [
        (s.batch, MAX_BATCH),
        (s.vl_tokens, MAX_VL_TOKENS),
        (s.text_len, MAX_TEXT_LEN),
        (s.steps, MAX_STEPS),
    ];
    for ((name, value), max) in flags {
        if value > max {
            return Err(Error::arg(
                context,
                name,
                format!("{value} is over the bound {max}"),
            ));
        }
    }
    let (v, a) = (&cfg.video, &cfg.action);
    let (hd2, layers) = (("2 hd", 2 * cfg.hd()), ("layers", cfg.layers));
    let tv = ("video tokens", cfg.video_tokens());
    let ta = ("action tokens", cfg.action_tokens());
    let tc = ("cond tokens", cfg.cond_tokens());
    let joint = ("video + action + VL tokens", tv.1 + ta.1 + s.vl_tokens.1);
    let (bt, n, lt, st) = (s.batch, s.vl_tokens, s.text_len, s.steps);
    let p = |what, factors| Product {
        what,
        field: "",
        factors,
        max: MAX_ELEMENTS,
    };
    let checks = [
        p(
            "vl.hidden [source_layers, B, N, vl.dim]",
            vec![
                ("vl.source_layers", cfg.vl.source_layers),
                bt,
                n,
                ("vl.dim", cfg.vl.dim),
            ],
        ),
        p(
            "the VL K/V cache [layers, B N, 2 hd]",
            vec![layers, bt, n, hd2],
        ),
        p(
            "the joint attention rows [B (video + action + VL tokens), 2 hd]",
            vec![bt, joint, hd2],
        ),
        p(
            "the condition K/V cache [layers, B cond tokens, 2 hd]",
            vec![layers, bt, tc, hd2],
        ),
        p(
            "text.context [B, L, text_dim]",
            vec![bt, lt, ("video.text_dim", v.text_dim)],
        ),
        p(
            "the text K/V cache [layers, B L, 2 hd]",
            vec![layers, bt, lt, hd2],
        ),
        p(
            "the video FFN rows [B video tokens, ffn_dim]",
            vec![bt, tv, ("video.ffn_dim", v.ffn_dim)],
        ),
        p(
            "video.noise [B, C, future_frames, H, W]",
            vec![bt, ("C future_frames H W", cfg.future_latent_len())],
        ),
        p(
            "video.cond_latent [B, C, cond_frames, H, W]",
            vec![bt, ("C cond_frames H W", cfg.cond_latent_len())],
        ),
        p(
            "the action FFN rows [B action tokens, ffn_dim]",
            vec![bt, ta, ("action.ffn_dim", a.ffn_dim)],
        ),
        p(
            "the telemetry [steps, layers, B action tokens, heads, 5]",
            vec![st, layers, bt, ta, ("heads", cfg.heads), ("5", 5)],
        ),
        p(
            "the time tables [1 + steps, 6 dim]",
            vec![(st.0, st.1 + 1), ("6 dim", 6 * v.dim.max(a.dim))],
        ),
    ];
    let flag_names = [bt.0, n.0, lt.0, st.0];
    for c in &checks {
        let flags: Vec<&str> = c
            .factors
            .iter()
            .map(|f| f.0)
            .filter(|f| flag_names.contains(f))
            .collect();
        c.check(|_, m| Error::arg(context, flags.join("/"), m))?;
    }
    Ok(())
}
