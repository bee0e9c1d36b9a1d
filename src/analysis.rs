//! Attention-routing analysis of `attention.allocation` (SPEC section 8).
//!
//! `R [B, steps, layers, 5]` (sources vl_text, vl_image, condition, future,
//! action) is averaged over steps per block; a *stage* is a range of blocks
//! (by default the thirds: shallow, intermediate, deep, as in the paper's
//! depth-wise specialisation table) and its row is the mean over its blocks.
//! Groups: VL = vl_text + vl_image, video = condition + future.

use crate::call::Source;
use crate::{Error, Result};

/// A range of blocks, inclusive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stage {
    pub name: String,
    pub first: usize,
    pub last: usize,
}

/// The paper's thirds: shallow, intermediate, deep.
pub fn thirds(layers: usize) -> Vec<Stage> {
    let a = layers / 3;
    let b = 2 * layers / 3;
    let mut v = Vec::new();
    for (name, first, last) in [
        ("shallow", 0, a),
        ("intermediate", a, b),
        ("deep", b, layers),
    ] {
        if last > first {
            v.push(Stage {
                name: format!("{name} ({}-{})", first, last - 1),
                first,
                last: last - 1,
            });
        }
    }
    v
}

/// Parse `0-9,10-19,20-29` into stages named by their range.
pub fn parse_stages(spec: &str, layers: usize) -> Result<Vec<Stage>> {
    let bad = |m: String| Error::arg("--stages", spec, m);
    spec.split(',')
        .map(|part| {
            let (a, b) = part.split_once('-').unwrap_or((part, part));
            let first: usize = a
                .trim()
                .parse()
                .map_err(|_| bad(format!("`{a}` is not a block index")))?;
            let last: usize = b
                .trim()
                .parse()
                .map_err(|_| bad(format!("`{b}` is not a block index")))?;
            if first > last || last >= layers {
                return Err(bad(format!(
                    "{first}-{last} is outside the model's blocks 0-{}",
                    layers.saturating_sub(1)
                )));
            }
            Ok(Stage {
                name: format!("blocks {first}-{last}"),
                first,
                last,
            })
        })
        .collect()
}

/// Per-block allocation of one sample averaged over steps: `[layers][5]`.
pub fn per_block(alloc: &[f32], sample: usize, steps: usize, layers: usize) -> Vec<[f64; 5]> {
    let mut out = vec![[0.0f64; 5]; layers];
    for j in 0..steps {
        for (l, row) in out.iter_mut().enumerate() {
            let o = ((sample * steps + j) * layers + l) * 5;
            for s in 0..5 {
                row[s] += alloc[o + s] as f64 / steps as f64;
            }
        }
    }
    out
}

/// Mean of `blocks` over a stage.
pub fn stage_mean(blocks: &[[f64; 5]], stage: &Stage) -> [f64; 5] {
    let n = (stage.last + 1 - stage.first) as f64;
    let mut m = [0.0; 5];
    for row in &blocks[stage.first..=stage.last] {
        for s in 0..5 {
            m[s] += row[s] / n;
        }
    }
    m
}

/// A printable stage table: groups VL / video / action, then the five sources.
pub fn stage_table(blocks: &[[f64; 5]], stages: &[Stage]) -> String {
    let mut s = format!(
        "{:<22} {:>6} {:>6} {:>6} | {:>8} {:>8} {:>9} {:>7} {:>7}\n",
        "stage",
        "VL",
        "video",
        "action",
        Source::VlText.name(),
        Source::VlImage.name(),
        Source::Condition.name(),
        Source::Future.name(),
        Source::Action.name()
    );
    for st in stages {
        let m = stage_mean(blocks, st);
        s.push_str(&format!(
            "{:<22} {:>6.3} {:>6.3} {:>6.3} | {:>8.3} {:>8.3} {:>9.3} {:>7.3} {:>7.3}\n",
            st.name,
            m[0] + m[1],
            m[2] + m[3],
            m[4],
            m[0],
            m[1],
            m[2],
            m[3],
            m[4]
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thirds_cover_every_block_once() {
        for layers in [1, 2, 3, 8, 30] {
            let st = thirds(layers);
            let covered: usize = st.iter().map(|s| s.last + 1 - s.first).sum();
            assert_eq!(covered, layers, "{st:?}");
            assert_eq!(st.last().unwrap().last, layers - 1);
        }
        assert_eq!(
            thirds(30)[1],
            Stage {
                name: "intermediate (10-19)".into(),
                first: 10,
                last: 19
            }
        );
    }

    #[test]
    fn stage_means_average_steps_and_blocks() {
        // B = 1, steps = 2, layers = 2: block 0 all on action, block 1 split.
        let alloc = [
            0., 0., 0., 0., 1., 0.2, 0.2, 0.2, 0.2, 0.2, 0., 0., 0., 0., 1., 0.4, 0., 0., 0.6, 0.,
        ];
        let b = per_block(&alloc, 0, 2, 2);
        assert!((b[1][0] - 0.3).abs() < 1e-6 && (b[1][3] - 0.4).abs() < 1e-6);
        let m = stage_mean(
            &b,
            &Stage {
                name: "all".into(),
                first: 0,
                last: 1,
            },
        );
        assert!((m[4] - 0.55).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn bad_stage_specs_name_the_argument() {
        assert!(parse_stages("0-3", 3)
            .unwrap_err()
            .to_string()
            .contains("--stages"));
        assert!(parse_stages("x", 3).is_err());
        assert_eq!(parse_stages("0-1,2", 3).unwrap().len(), 2);
    }
}
