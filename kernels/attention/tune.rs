//! The attention family's side of the autotuner: an [`AttentionShape`] is
//! a launch class whose candidates are [`candidates`] (the matrix-unit
//! override sets, or the SIMT kernels), whose self-check is a
//! self-attention of 53 rows (off every tile edge) against
//! [`attention_cpu`], and whose timing problem is a self-attention over as
//! many query tiles as the class's launch has.

use std::collections::BTreeMap;

use super::{
    attention_cpu, attention_gpu, candidates, joint_segments, AttentionArgs, AttentionShape,
    AttentionStrategy, QuerySeg, Stream, TileList, Visibility, BQ, COOP_TOLERANCE, TOLERANCE,
};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Timed, Tunable};
use crate::rng::SplitMix64;
use crate::tensor::{encode, quantize, Dtype, Tensor};
use crate::tune::parse_params;
use crate::Precision;

/// Rows of the self-check problem: off every tile edge.
pub const PROBE_ROWS: usize = 53;

/// A self-attention over one fused Q/K/V stream of `rows` rows.
struct Problem {
    qkv: Vec<f32>,
    segs: Vec<QuerySeg>,
    x: Tensor,
    out: Tensor,
    qt: Tensor,
    kt: Tensor,
    n_qtiles: usize,
}

impl Problem {
    fn new(gpu: &dyn Gpu, s: &AttentionShape, rows: usize, seed: u64) -> Result<Problem> {
        let width = s.heads * s.head_dim;
        let mut rng = SplitMix64::new(seed);
        let dtype = if s.kv_f16 { Dtype::F16 } else { Dtype::F32 };
        let qkv = quantize(&rng.uniform_f32(rows * 3 * width, -1.0, 1.0), dtype);
        let stream = Stream {
            name: "x".into(),
            input: 0,
            q_base: 0,
            k_base: width,
            v_base: 2 * width,
            ld: 3 * width,
            sample_rows: rows,
            rows: vec![rows],
            width,
            source: None,
            row_sources: None,
            o_base: 0,
            o_ld: width,
            inject_row0: 0,
            q_place: None,
        };
        let vis = Visibility::default().with("x", &["x"]);
        let segs = joint_segments(&[stream], &["x"], &vis, 1, false)?;
        let tl = TileList::build(&segs, width, &[rows * 3 * width, 0, 0, 0, 0])?;
        let u32s = |v: &[u32]| -> Vec<u8> { bytemuck::cast_slice(v).to_vec() };
        Ok(Problem {
            x: gpu.upload_bytes("tune.qkv", &[rows, 3 * width], dtype, &encode(&qkv, dtype))?,
            out: gpu.upload_bytes(
                "tune.out",
                &[rows, width],
                Dtype::F32,
                &vec![0u8; rows * width * 4],
            )?,
            qt: gpu.upload_bytes(
                "tune.qtiles",
                &[tl.qtiles.len()],
                Dtype::U32,
                &u32s(&tl.qtiles),
            )?,
            kt: gpu.upload_bytes(
                "tune.ktiles",
                &[tl.ktiles.len()],
                Dtype::U32,
                &u32s(&tl.ktiles),
            )?,
            n_qtiles: tl.n_qtiles,
            qkv,
            segs,
        })
    }

    fn args<'a>(&'a self, s: &AttentionShape, strategy: AttentionStrategy) -> AttentionArgs<'a> {
        let mut a = AttentionArgs::new(
            "tune",
            s.heads,
            s.head_dim,
            [Some(&self.x), None, None, None, None],
            &self.out,
            &self.qt,
            &self.kt,
            self.n_qtiles,
        );
        a.kv_f16 = s.kv_f16;
        a.strategy = strategy;
        a
    }
}

fn strategy(c: &str) -> Result<AttentionStrategy> {
    AttentionStrategy::parse(c).ok_or_else(|| {
        Error::arg(
            "tune",
            "candidate",
            format!("unknown attention kernel {c:?}"),
        )
    })
}

impl Tunable for AttentionShape {
    fn key(&self) -> String {
        AttentionShape::key(self)
    }

    fn candidates(&self, gpu: &dyn Gpu) -> Vec<String> {
        candidates(gpu, self)
            .iter()
            .map(AttentionStrategy::name)
            .collect()
    }

    fn check(&self, gpu: &dyn Gpu, c: &str) -> Result<f64> {
        let p = Problem::new(gpu, self, PROBE_ROWS, 29)?;
        gpu.run(
            "tune self-check",
            &attention_gpu(gpu, &p.args(self, strategy(c)?))?,
        )?;
        let bytes = gpu.download_bytes(&p.out)?;
        let got: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes[..p.out.numel() * 4]);
        let (qkv, tol) = match self.precision {
            Precision::F16 => (quantize(&p.qkv, Dtype::F16), COOP_TOLERANCE),
            Precision::F32 => (p.qkv.clone(), TOLERANCE),
        };
        let mut want = vec![0.0f32; got.len()];
        attention_cpu(
            [&qkv, &[], &[], &[], &[]],
            &p.segs,
            self.heads,
            self.head_dim,
            0,
            None,
            0,
            &mut want,
        );
        let r = tol.compare(&got, &want);
        if !r.ok {
            return Err(Error::Internal(format!(
                "disagrees with the CPU reference: {r}"
            )));
        }
        Ok(r.worst_abs as f64)
    }

    fn timing(&self, gpu: &dyn Gpu, c: &str) -> Result<Timed> {
        let rows = (self.query_tiles * BQ).max(4 * BQ);
        let p = Problem::new(gpu, self, rows, 31)?;
        let dispatches = attention_gpu(gpu, &p.args(self, strategy(c)?))?;
        Ok(Timed {
            dispatches,
            keep: vec![p.x, p.out, p.qt, p.kt],
        })
    }

    fn params(&self, c: &str) -> BTreeMap<String, u32> {
        parse_params(c)
    }
}
