//! `greedy_step` (greedy decoding's stop rule, SPEC section 12) against
//! its CPU reference: random id streams over every step of a loop, batches
//! that are not multiples of the workgroup, several end ids, samples that
//! end at the first step, later or never; reports the first differing slot.

mod common;

use ewam::kernels::greedy::*;
use ewam::kernels::rng::SplitMix64;
use ewam::kernels::Dtype;

#[test]
fn greedy_step_matches_cpu_over_whole_loops() {
    let Some(ctx) = common::ctx() else { return };
    let mut rng = SplitMix64::new(22);
    let mut ended = 0;
    for (batch, max_tokens, vocab, ends) in [
        (1, 1, 4, vec![2u32]),
        (2, 12, 64, vec![2, 32]),
        (3, 7, 5, vec![0, 4]),
        (65, 9, 16, vec![3]),
        (130, 24, 40, vec![1, 2, 39]),
    ] {
        let n = state_len(batch, max_tokens);
        // Garbage from an earlier call: step 0 must reset it.
        let junk: Vec<u32> = (0..n).map(|_| rng.next_u64() as u32).collect();
        let st = ctx.upload_u32("state", &[n], &junk).unwrap();
        let et = ctx.upload_u32("ends", &[ends.len()], &ends).unwrap();
        let it = ctx.zeros("ids", &[batch], Dtype::U32).unwrap();
        let mut want = junk.clone();
        for step in 0..max_tokens {
            let ids: Vec<u32> = (0..batch)
                .map(|_| (rng.next_u64() % vocab as u64) as u32)
                .collect();
            ctx.write_bytes(&it, bytemuck::cast_slice(&ids)).unwrap();
            let a = GreedyArgs {
                ids: &it,
                ends: &et,
                state: &st,
                batch,
                max_tokens,
                step,
            };
            let d = greedy_step_gpu(ctx, &a).unwrap();
            ctx.run("greedy", &[d]).unwrap();
            greedy_step_cpu(&mut want, &ids, &ends, max_tokens, step);
            let got = ctx.download_u32(&st).unwrap();
            if let Some(i) = (0..n).find(|&i| got[i] != want[i]) {
                panic!(
                    "batch {batch} max_tokens {max_tokens} step {step}: slot {i} gpu {} cpu {}",
                    got[i], want[i]
                );
            }
        }
        ended += want[batch * max_tokens + batch..].iter().sum::<u32>();
        // Lengths count the slots written before the end.
        for b in 0..batch {
            let row = &want[b * max_tokens..(b + 1) * max_tokens];
            let len = want[batch * max_tokens + b] as usize;
            assert!(row[..len]
                .iter()
                .all(|&t| t != NO_TOKEN && !ends.contains(&t)));
            assert!(row[len..].iter().all(|&t| t == NO_TOKEN));
        }
    }
    assert!(
        ended > 0,
        "no sample ended: the sweep does not test the stop"
    );
    eprintln!("greedy_step: {ended} samples ended early, every slot exact");
}

#[test]
fn greedy_step_names_bad_arguments() {
    let Some(ctx) = common::ctx() else { return };
    let st = ctx.zeros("state", &[state_len(2, 4)], Dtype::U32).unwrap();
    let ids = ctx.zeros("ids", &[2], Dtype::U32).unwrap();
    let ends = ctx.zeros("ends", &[1], Dtype::U32).unwrap();
    let f = ctx.zeros("f", &[2], Dtype::F32).unwrap();
    let run = |ids, state, batch, max_tokens, step| {
        greedy_step_gpu(
            ctx,
            &GreedyArgs {
                ids,
                ends: &ends,
                state,
                batch,
                max_tokens,
                step,
            },
        )
        .unwrap_err()
        .to_string()
    };
    let e = run(&ids, &st, 2, 4, 4);
    assert!(e.contains("step"), "{e}");
    let e = run(&ids, &st, 2, 5, 0);
    assert!(e.contains("state"), "{e}");
    let e = run(&f, &st, 2, 4, 0);
    assert!(e.contains("ids"), "{e}");
    let e = run(&ids, &st, 0, 4, 0);
    assert!(e.contains("batch/max_tokens"), "{e}");
}
