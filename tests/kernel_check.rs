//! The non-finite checks against their CPU reference: counts per group and
//! the earliest (step, code) slot, dense and strided, large groups (the
//! grid-stride loop), and every kind of non-finite bit pattern.

mod common;

use ewam::kernels::check::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;

/// `x` of `groups` groups of `n` (stride `stride`) with non-finite values
/// planted in some groups (NaN, +Inf, -Inf, a NaN payload), none in others.
fn planted(rng: &mut SplitMix64, groups: usize, n: usize, stride: usize) -> Vec<f32> {
    let mut x = common::rand(rng, (groups - 1) * stride + n);
    let bad = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(0xffc0_1234),
    ];
    for g in (0..groups).filter(|g| g % 3 != 1) {
        for k in 0..=(g % 4) {
            let i = rng.below(n);
            x[g * stride + i] = bad[(g + k) % bad.len()];
        }
    }
    // Finite extremes must not count.
    x[0] = f32::MAX;
    x[(groups - 1) * stride + n - 1] = -f32::MAX;
    x
}

#[test]
fn check_counts_match_cpu() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(11);
    for (groups, n, stride) in [(1, 1, 1), (3, 63, 63), (5, 200, 257), (2, 70_000, 70_000)] {
        let x = planted(&mut rng, groups, n, stride);
        let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
        // Two leading slots that the launch must not touch.
        let ft = ctx.zeros("flags", &[groups + 2], Dtype::U32).unwrap();
        let d = check_finite_gpu(
            ctx,
            &CheckArgs {
                label: "check",
                x: &xt,
                groups,
                n,
                x_group_stride: stride,
                flags: &ft,
                flags_offset: 2,
                mode: CheckMode::Count,
            },
        )
        .unwrap();
        ctx.run("check", &[d]).unwrap();
        let got = ctx.download_u32(&ft).unwrap();
        let want = count_nonfinite_cpu(&x, groups, n, stride);
        assert_eq!(&got[..2], &[0, 0], "g={groups} n={n}");
        assert_eq!(&got[2..], &want[..], "g={groups} n={n} stride={stride}");
        assert!(want.iter().any(|&c| c > 0) || groups == 1);
    }
}

#[test]
fn check_first_keeps_the_earliest_code() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(12);
    let (groups, n) = (4, 1000);
    let x = planted(&mut rng, groups, n, n);
    let xt = ctx.upload_f32("x", &[x.len()], &x).unwrap();
    let ft = ctx
        .upload_u32("flags", &[groups], &vec![NONE; groups])
        .unwrap();
    let mut want = vec![NONE; groups];
    // Steps 2 then 1 (codes 5 and 3, 8 codes per step): the smaller value wins.
    for (step, code) in [(2u32, 5u32), (1, 3), (1, 7)] {
        let st = ctx.upload_u32("step", &[1], &[step]).unwrap();
        let d = check_finite_gpu(
            ctx,
            &CheckArgs {
                label: "check",
                x: &xt,
                groups,
                n,
                x_group_stride: n,
                flags: &ft,
                flags_offset: 0,
                mode: CheckMode::First {
                    step: &st,
                    step_mul: 8,
                    code,
                },
            },
        )
        .unwrap();
        ctx.run("check", &[d]).unwrap();
        first_nonfinite_cpu(&x, groups, n, n, step * 8 + code, &mut want);
    }
    let got = ctx.download_u32(&ft).unwrap();
    assert_eq!(got, want);
    assert_eq!(want[1], NONE, "group 1 has no non-finite values");
    assert_eq!(want[0], 8 + 3);
}

#[test]
fn check_rejects_bad_arguments() {
    let Some(ctx) = common::ctx() else { return };
    let xt = ctx.zeros("x", &[10], Dtype::F32).unwrap();
    let ft = ctx.zeros("flags", &[2], Dtype::U32).unwrap();
    let args = |groups, n, flags_offset| CheckArgs {
        label: "check",
        x: &xt,
        groups,
        n,
        x_group_stride: n,
        flags: &ft,
        flags_offset,
        mode: CheckMode::Count,
    };
    common::expect_err(check_finite_gpu(ctx, &args(2, 6, 0)), &["check", "`x`"]);
    common::expect_err(check_finite_gpu(ctx, &args(2, 5, 1)), &["check", "`flags`"]);
    common::expect_err(check_finite_gpu(ctx, &args(0, 5, 0)), &["check", "groups"]);
    assert!(check_finite_gpu(ctx, &args(2, 5, 0)).is_ok());
}
