//! The VAE kernels against diffusers' own layers (`tests/fixtures/vae_layers/`,
//! written by `tools/vae_layer_fixtures.py`, float32): a single-frame
//! `WanCausalConv3d` 3x3x3 and 1x1x1 (the conv kernel on tap 2 / tap 0 of
//! the 3-D weight), `WanResample`'s downsample2d (ZeroPad2d(0, 1, 0, 1) +
//! 3x3 stride 2), `WanRMS_norm` with and without the SiLU after it,
//! `AvgDown3D` (factor_t 2 and 1), `DupUp3D` (first chunk, a later chunk,
//! factor_t 1), `patchify` / `unpatchify` and the nearest-exact 2x
//! upsample. The tolerances are the kernels' own with the term count
//! doubled (torch rounds its f32 sums in its own order too).

mod common;

use ewam::files::arrays::{read_arrays, Arrays};
use ewam::kernels::channel_norm::{self, channel_norm_gpu, ChannelNormArgs};
use ewam::kernels::conv2d::{self, conv2d_gpu, Conv2dArgs, Geometry};
use ewam::kernels::shuffle::{self, shuffle_gpu, Shuffle, ShuffleArgs};
use ewam::kernels::{Dtype, Tensor, Tolerance};
use ewam::Context;

fn layers() -> Arrays {
    let p = common::files::fixture("vae_layers", "layers");
    read_arrays(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn up(ctx: &Context, a: &Arrays, name: &str) -> Tensor {
    let x = &a[name];
    ctx.upload_f32(name, &x.shape, x.as_f32().unwrap()).unwrap()
}

fn compare(ctx: &Context, what: &str, tol: Tolerance, y: &Tensor, a: &Arrays, name: &str) {
    let got = ctx.download(y).unwrap();
    let r = tol.compare(&got, a[name].as_f32().unwrap());
    assert!(r.ok, "{what} against diffusers: {r}");
    eprintln!(
        "{what}: worst abs {:.2e} at {} (rel L2 {:.2e})",
        r.worst_abs, r.worst_index, r.rel_l2
    );
}

#[test]
fn conv_layers_match_diffusers() {
    let Some(ctx) = common::ctx() else { return };
    let a = layers();
    for (name, g) in [
        ("causal3", Geometry::Same3x3),
        ("causal1", Geometry::Pointwise),
        ("down", Geometry::Down3x3),
    ] {
        let x = up(ctx, &a, &format!("{name}.x"));
        let w = up(ctx, &a, &format!("{name}.weight"));
        let b = up(ctx, &a, &format!("{name}.bias"));
        let ys = &a[&format!("{name}.y")].shape;
        let y = ctx.zeros("y", ys, Dtype::F32).unwrap();
        let [f, _, h, wd] = x.shape[..] else {
            panic!("{name}.x rank")
        };
        let mut args = Conv2dArgs::new(name, &x, &w, &y, f, h, wd, g);
        args.bias = Some(&b);
        assert_eq!(args.shape.out_hw(), (ys[2], ys[3]), "{name}: output size");
        let d = conv2d_gpu(ctx, &args).unwrap();
        ctx.run(name, &[d]).unwrap();
        let tol = conv2d::tolerance(2 * args.shape.k());
        compare(ctx, name, tol, &y, &a, &format!("{name}.y"));
    }
}

#[test]
fn channel_norm_matches_diffusers() {
    let Some(ctx) = common::ctx() else { return };
    let a = layers();
    let x = up(ctx, &a, "norm.x");
    let g = up(ctx, &a, "norm.gamma");
    let [f, c, h, w] = x.shape[..] else {
        panic!("norm.x rank")
    };
    for (silu, want) in [(false, "norm.y"), (true, "norm.y_silu")] {
        let y = ctx.zeros("y", &x.shape, Dtype::F32).unwrap();
        let args = ChannelNormArgs {
            label: want,
            x: &x,
            gamma: &g,
            bias: None,
            y: &y,
            frames: f,
            channels: c,
            pixels: h * w,
            silu,
        };
        let d = channel_norm_gpu(ctx, &args).unwrap();
        ctx.run(want, &[d]).unwrap();
        compare(ctx, want, channel_norm::tolerance(2 * c), &y, &a, want);
    }
}

#[test]
fn shuffles_match_diffusers() {
    let Some(ctx) = common::ctx() else { return };
    let a = layers();
    let cases = [
        ("avgdown_t2", Shuffle::avg_down(8, 16, 2)),
        ("avgdown_t1", Shuffle::avg_down(16, 16, 1)),
        ("dupup_first", Shuffle::dup_up(16, 16, 2, true)),
        ("dupup_chunk", Shuffle::dup_up(16, 16, 2, false)),
        ("dupup_t1", Shuffle::dup_up(16, 8, 1, false)),
        ("patchify", Shuffle::patchify()),
        ("unpatchify", Shuffle::unpatchify()),
        ("upsample", Shuffle::Upsample2x),
    ];
    for (name, op) in cases {
        let x = up(ctx, &a, &format!("{name}.x"));
        let ys = &a[&format!("{name}.y")].shape;
        let y = ctx.zeros("y", ys, Dtype::F32).unwrap();
        let [f, c, h, w] = x.shape[..] else {
            panic!("{name}.x rank")
        };
        assert_eq!(
            op.out_dims(f, c, h, w).unwrap()[..],
            ys[..],
            "{name}: output shape"
        );
        let args = ShuffleArgs {
            label: name,
            x: &x,
            y: &y,
            frames: f,
            channels: c,
            h,
            w,
            op,
            clamp: None,
        };
        let d = shuffle_gpu(ctx, &args).unwrap();
        ctx.run(name, &[d]).unwrap();
        compare(ctx, name, shuffle::TOLERANCE, &y, &a, &format!("{name}.y"));
    }
}
