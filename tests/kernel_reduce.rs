//! `mean_rows` against its CPU reference, dense and through row maps.

mod common;

use ewam::kernels::reduce::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::{Dtype, RowMap};

#[test]
fn mean_rows_matches_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(3);
    for (groups, rows, cols, grouped) in [
        (1, 1, 1, false),
        (2, 21, 63, false),
        (3, 19, 65, true),
        (8, 21, 1024, true),
    ] {
        // Grouped: each group's rows sit at rows 2.. of a 25-row block, ld cols + 3.
        let map = if grouped {
            RowMap::grouped(cols + 3, rows, rows + 4, 2)
        } else {
            RowMap::dense(cols)
        };
        let x = common::rand(&mut rng, map.extent(groups * rows, cols));
        let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
        let ot = ctx.zeros("out", &[groups * cols], Dtype::F32).unwrap();
        let d = mean_rows_gpu(
            ctx,
            &MeanRowsArgs {
                x: &xt,
                x_rows: map,
                out: &ot,
                groups,
                rows,
                cols,
            },
        )
        .unwrap();
        ctx.run("mean_rows", &[d]).unwrap();
        let got = ctx.download(&ot).unwrap();
        let want = mean_rows_cpu(&x, map, groups, rows, cols);
        let r = TOLERANCE.compare(&got, &want);
        assert!(r.ok, "mean_rows g={groups} r={rows} c={cols}: {r}");
    }
}

#[test]
fn mean_rows_rejects_short_input() {
    let Some(ctx) = common::ctx() else { return };
    let xt = ctx.zeros("x", &[10], Dtype::F32).unwrap();
    let ot = ctx.zeros("out", &[4], Dtype::F32).unwrap();
    let e = mean_rows_gpu(
        ctx,
        &MeanRowsArgs {
            x: &xt,
            x_rows: RowMap::dense(4),
            out: &ot,
            groups: 1,
            rows: 3,
            cols: 4,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("mean_rows") && e.contains("`x`"), "{e}");
}
