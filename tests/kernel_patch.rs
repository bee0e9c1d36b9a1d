//! patchify / unpatchify on the adapter against the loop-nest CPU
//! references: several geometries (the paper's [1, 2, 2] patches, temporal
//! patches, odd sizes), token rows written after each sample's condition
//! tokens through a row map, and explicit spot checks of the orderings.

mod common;

use common::expect_err;

use ewam::kernels::patch::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};
use ewam::Context;

const SENTINEL: f32 = -777.0;

fn geometries() -> Vec<PatchGeometry> {
    let g = |batch, chans, frames, height, width, patch| PatchGeometry {
        batch,
        chans,
        frames,
        height,
        width,
        patch,
    };
    vec![
        g(1, 1, 1, 1, 1, [1, 1, 1]),
        g(2, 3, 2, 4, 6, [1, 2, 2]),
        g(1, 4, 4, 4, 4, [2, 2, 2]),
        g(3, 5, 3, 6, 10, [1, 3, 5]),
        // The paper's future latent at reduced channels: 2 frames of 20 x 24.
        g(2, 7, 2, 20, 24, [1, 2, 2]),
    ]
}

/// Token rows of the video stream: `cond` condition tokens, then this
/// latent's T tokens, then one spare row, per sample; ld = features + 3.
fn stream_rows(g: &PatchGeometry, cond: usize) -> (RowMap, usize) {
    let t = g.tokens_per_sample();
    let ld = g.features() + 3;
    let map = RowMap::grouped(ld, t, cond + t + 1, cond);
    (map, g.batch * (cond + t + 1) * ld)
}

fn run_patchify(
    ctx: &Context,
    seed: u64,
    g: PatchGeometry,
    cond: usize,
) -> (Vec<f32>, Vec<f32>, RowMap) {
    let mut rng = SplitMix64::new(seed);
    let lat = common::rand(&mut rng, g.latent_len());
    let (rows, len) = stream_rows(&g, cond);
    let tok0 = vec![SENTINEL; len];
    let lt = ctx
        .upload_f32(
            "latent",
            &[g.batch, g.chans, g.frames, g.height, g.width],
            &lat,
        )
        .unwrap();
    let tt = ctx.upload_f32("video.x", &[len], &tok0).unwrap();
    let a = PatchifyArgs {
        label: "test",
        latent: &lt,
        geometry: g,
        tokens: &tt,
        token_rows: rows,
    };
    ctx.run("patchify", &[patchify_gpu(ctx, &a).unwrap()])
        .unwrap();
    let got = ctx.download(&tt).unwrap();
    let mut want = tok0;
    patchify_cpu(&lat, &g, &mut want, rows);
    let r = TOLERANCE.compare(&got, &want);
    assert!(r.ok, "patchify {g:?} cond={cond}: {r}");
    (lat, got, rows)
}

#[test]
fn patchify_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    for (i, g) in geometries().into_iter().enumerate() {
        for cond in [0, g.tokens_per_sample() / 2 + 1] {
            run_patchify(ctx, 10 + i as u64, g, cond);
        }
    }
}

#[test]
fn unpatchify_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(20);
    for g in geometries() {
        for cond in [0, 5] {
            let (rows, len) = stream_rows(&g, cond);
            let tok = common::rand(&mut rng, len);
            let tt = ctx.upload_f32("head.out", &[len], &tok).unwrap();
            let lat0 = vec![SENTINEL; g.latent_len() + 3];
            let lt = ctx.upload_f32("latent", &[lat0.len()], &lat0).unwrap();
            let a = UnpatchifyArgs {
                label: "test",
                tokens: &tt,
                token_rows: rows,
                geometry: g,
                latent: &lt,
            };
            ctx.run("unpatchify", &[unpatchify_gpu(ctx, &a).unwrap()])
                .unwrap();
            let got = ctx.download(&lt).unwrap();
            let mut want = lat0;
            unpatchify_cpu(&tok, rows, &g, &mut want);
            let r = TOLERANCE.compare(&got, &want);
            assert!(r.ok, "unpatchify {g:?} cond={cond}: {r}");
        }
    }
}

/// Guards the orderings against the SPEC by hand: tokens (f, row, col)
/// row-major with features (c, p, q, r); head rows (p, q, r, c).
#[test]
fn patch_orderings_by_hand() {
    let Some(ctx) = common::ctx() else { return };
    let g = PatchGeometry {
        batch: 1,
        chans: 2,
        frames: 2,
        height: 2,
        width: 4,
        patch: [1, 2, 2],
    };
    let (lat, tok, rows) = run_patchify(ctx, 30, g, 0);
    let at = |c: usize, f: usize, y: usize, x: usize| lat[((c * 2 + f) * 2 + y) * 4 + x];
    let row = |t: usize| &tok[rows.phys(t) * rows.ld..][..8];
    // Token 1 = (f 0, row 0, col 1): channel 0's 2x2 patch, then channel 1's.
    let want1 = [
        at(0, 0, 0, 2),
        at(0, 0, 0, 3),
        at(0, 0, 1, 2),
        at(0, 0, 1, 3),
        at(1, 0, 0, 2),
        at(1, 0, 0, 3),
        at(1, 0, 1, 2),
        at(1, 0, 1, 3),
    ];
    assert_eq!(row(1), want1);
    // Token 2 = (f 1, row 0, col 0).
    assert_eq!(row(2)[0], at(0, 1, 0, 0));
    assert_eq!(row(2)[7], at(1, 1, 1, 1));

    // unpatchify of head rows whose value encodes (token, feature).
    let t = g.tokens_per_sample();
    let k = g.features();
    let head: Vec<f32> = (0..t * k).map(|e| e as f32).collect();
    let ht = ctx.upload_f32("head", &[t, k], &head).unwrap();
    let lt = ctx.zeros("lat", &[1, 2, 2, 2, 4], Dtype::F32).unwrap();
    let a = UnpatchifyArgs {
        label: "hand",
        tokens: &ht,
        token_rows: RowMap::dense(k),
        geometry: g,
        latent: &lt,
    };
    ctx.run("unpatchify", &[unpatchify_gpu(ctx, &a).unwrap()])
        .unwrap();
    let out = ctx.download(&lt).unwrap();
    let o = |c: usize, f: usize, y: usize, x: usize| out[((c * 2 + f) * 2 + y) * 4 + x];
    // Token 3 = (f 1, row 0, col 1); feature ((p * 2 + q) * 2 + r) * C + c.
    assert_eq!(o(1, 1, 1, 2), (3 * k + 2 * 2 + 1) as f32); // q 1, r 0, c 1
    assert_eq!(o(0, 1, 0, 3), (3 * k + 2) as f32); // q 0, r 1, c 0
}

/// Bad input at the launcher is an error naming the kernel and argument.
#[test]
fn patch_rejects_bad_arguments_by_name() {
    let Some(ctx) = common::ctx() else { return };
    let g = PatchGeometry {
        batch: 1,
        chans: 2,
        frames: 1,
        height: 4,
        width: 4,
        patch: [1, 2, 2],
    };
    let lat = ctx.zeros("lat", &[1, 2, 1, 4, 4], Dtype::F32).unwrap();
    let lat_bad = ctx.zeros("lat_bad", &[1, 2, 1, 4, 5], Dtype::F32).unwrap();
    let lat_h = ctx.zeros("lat_h", &[32], Dtype::BF16).unwrap();
    let tok = ctx.zeros("tok", &[4, 8], Dtype::F32).unwrap();
    let tok_small = ctx.zeros("tok_small", &[3, 8], Dtype::F32).unwrap();
    let base = PatchifyArgs {
        label: "bad",
        latent: &lat,
        geometry: g,
        tokens: &tok,
        token_rows: RowMap::dense(8),
    };
    let mut a = base;
    a.geometry.width = 5;
    expect_err(
        patchify_gpu(ctx, &a),
        &["patchify `bad`", "`geometry.width`", "multiple"],
    );
    let mut a = base;
    a.latent = &lat_bad;
    expect_err(patchify_gpu(ctx, &a), &["`latent`", "[1, 2, 1, 4, 4]"]);
    let mut a = base;
    a.latent = &lat_h;
    expect_err(patchify_gpu(ctx, &a), &["`latent`", "bf16"]);
    let mut a = base;
    a.tokens = &tok_small;
    expect_err(patchify_gpu(ctx, &a), &["`tokens`", "at least 32"]);
    let mut a = base;
    a.token_rows = RowMap::dense(7);
    expect_err(patchify_gpu(ctx, &a), &["`token_rows.ld`"]);
    let u = UnpatchifyArgs {
        label: "bad",
        tokens: &tok,
        token_rows: RowMap::dense(8),
        geometry: g,
        latent: &tok,
    };
    expect_err(unpatchify_gpu(ctx, &u), &["unpatchify `bad`", "`latent`"]);
    let mut u2 = u;
    u2.latent = &lat;
    u2.geometry.patch = [0, 2, 2];
    expect_err(unpatchify_gpu(ctx, &u2), &["`geometry`"]);
}
