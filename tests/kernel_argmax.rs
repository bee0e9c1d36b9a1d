//! `argmax_rows` (greedy decoding, SPEC section 12) against its CPU
//! reference over vocabulary sizes that are multiples of nothing, with ties
//! (the lowest id wins), NaN (never wins), -inf and a row stride; reports
//! the first mismatching row.

mod common;

use ewam::kernels::argmax::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;

#[test]
fn argmax_matches_cpu_across_vocabularies_ties_and_nan() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(12);
    let mut checked = 0;
    for (rows, vocab, pad) in [
        (1, 1, 0),
        (3, 2, 1),
        (2, 7, 0),
        (5, 255, 3),
        (4, 256, 0),
        (3, 257, 5),
        (2, 1_001, 0),
        (6, 4_099, 7),
        (1, 151_936, 0),
    ] {
        let ld = vocab + pad;
        let mut x = rng.normals(rows * ld);
        for r in 0..rows {
            let row = &mut x[r * ld..r * ld + vocab];
            match r % 4 {
                // A tie for the maximum at two ids (the lower must win).
                1 if vocab > 2 => {
                    let (a, b) = (vocab / 3, vocab - 1);
                    row[a] = 9.0;
                    row[b] = 9.0;
                }
                // NaN where the maximum would be, -inf elsewhere.
                2 => {
                    row[vocab / 2] = f32::NAN;
                    row[0] = f32::NEG_INFINITY;
                }
                // Every value equal: id 0.
                3 => row.fill(0.5),
                _ => {}
            }
        }
        let xt = ctx.upload_f32("logits", &[x.len()], &x).unwrap();
        let ot = ctx.zeros("ids", &[rows], Dtype::U32).unwrap();
        let d = argmax_gpu(
            ctx,
            &ArgmaxArgs {
                x: &xt,
                x_ld: ld,
                out: &ot,
                rows,
                vocab,
            },
        )
        .unwrap();
        ctx.run("argmax", &[d]).unwrap();
        let got = ctx.download_u32(&ot).unwrap();
        let want = argmax_cpu(&x, ld, rows, vocab);
        if let Some(r) = (0..rows).find(|&r| got[r] != want[r]) {
            panic!(
                "vocab {vocab} ld {ld}: row {r} gpu id {} cpu id {}",
                got[r], want[r]
            );
        }
        checked += rows;
    }
    eprintln!("argmax: {checked} rows over 9 vocabulary sizes, every id exact");
}

#[test]
fn argmax_reference_rules() {
    // Ties: the lowest id; NaN never wins; a row of NaN gives 0.
    assert_eq!(argmax_cpu(&[1.0, 3.0, 3.0, 2.0], 4, 1, 4), [1]);
    assert_eq!(argmax_cpu(&[1.0, f32::NAN, 0.5], 3, 1, 3), [0]);
    assert_eq!(argmax_cpu(&[f32::NAN, f32::NAN], 2, 1, 2), [0]);
    assert_eq!(argmax_cpu(&[f32::NEG_INFINITY, -1e30], 2, 1, 2), [1]);
    // Rows past `vocab` in the stride are not read.
    assert_eq!(
        argmax_cpu(&[0.0, 1.0, 99.0, 2.0, 0.0, 99.0], 3, 2, 2),
        [1, 0]
    );
}

#[test]
fn argmax_names_bad_arguments() {
    let Some(ctx) = common::ctx() else { return };
    let xt = ctx.zeros("x", &[10], Dtype::F32).unwrap();
    let ot = ctx.zeros("out", &[2], Dtype::U32).unwrap();
    let bad = |rows, vocab, x_ld| {
        argmax_gpu(
            ctx,
            &ArgmaxArgs {
                x: &xt,
                x_ld,
                out: &ot,
                rows,
                vocab,
            },
        )
        .unwrap_err()
        .to_string()
    };
    let e = bad(2, 6, 6);
    assert!(e.contains("argmax_rows") && e.contains("`x`"), "{e}");
    let e = bad(1, 6, 5);
    assert!(e.contains("x_ld"), "{e}");
    let e = bad(0, 6, 6);
    assert!(e.contains("rows/vocab"), "{e}");
    let f = ctx.zeros("f", &[2], Dtype::F32).unwrap();
    let e = argmax_gpu(
        ctx,
        &ArgmaxArgs {
            x: &xt,
            x_ld: 5,
            out: &f,
            rows: 2,
            vocab: 5,
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("out"), "{e}");
}
