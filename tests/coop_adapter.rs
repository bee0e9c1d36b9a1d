//! Cooperative matrices (tensor cores) on the adapter: the Context reports
//! the adapter's configurations and has the feature on, and a WGSL GEMM
//! through `coop_mat` types matches a CPU reference exactly.
//!
//! Without cooperative matrices (bookworm's llvmpipe, `EWAM_COOP=off`) the
//! tests skip with a line, also under `CI=true`; with `EWAM_REQUIRE_COOP=1`
//! (CI's step under `tools/mesa-next-run`, Mesa 26's lavapipe) they fail.
//! Run them there with
//!
//! ```sh
//! tools/mesa-next.sh
//! EWAM_REQUIRE_COOP=1 CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER=$PWD/tools/mesa-next-run \
//!     cargo test --release --test coop_adapter
//! ```

mod common;

use std::io::Write;

use ewam::context::{describe_cooperative, COOPERATIVE_FEATURE};
use ewam::kernels::gpu::scoped;
use ewam::kernels::{Dtype, Gpu};
use ewam::Context;
use wgpu::{CooperativeMatrixProperties as Coop, CooperativeScalarType as Scalar};

const REQUIRE: &str = "EWAM_REQUIRE_COOP";

/// The shared context when it has cooperative matrices; otherwise the test
/// skips (or fails under `EWAM_REQUIRE_COOP=1`) naming why.
fn coop_ctx() -> Option<&'static Context> {
    let ctx = common::ctx()?;
    if ctx.cooperative_matrices().is_empty() {
        let why = if !ewam::context::cooperative_allowed() {
            "EWAM_COOP=off"
        } else {
            "the adapter reports no cooperative matrices (run under tools/mesa-next-run)"
        };
        common::skip_unless_required(REQUIRE, &format!("{why}; adapter {}", ctx.describe()));
        return None;
    }
    Some(ctx)
}

/// The first square configuration with f16 operands and `cr` results.
fn square_f16(ctx: &Context, cr: Scalar) -> Option<Coop> {
    ctx.cooperative_matrices()
        .iter()
        .copied()
        .find(|p| p.ab_type == Scalar::F16 && p.cr_type == cr && p.m_size == p.n_size)
        .filter(|p| p.k_size == p.m_size)
}

#[test]
fn context_reports_the_adapter_configurations() {
    let Some(ctx) = coop_ctx() else { return };
    let adapter = ctx.adapter().cooperative_matrix_properties();
    let ours = ctx.cooperative_matrices();
    let names: Vec<String> = ours.iter().map(describe_cooperative).collect();
    eprintln!("{}: {}", ctx.describe(), names.join(", "));
    assert_eq!(ours, &adapter[..], "the Context keeps the adapter's list");
    assert!(
        ctx.features().contains(COOPERATIVE_FEATURE),
        "device opened without {COOPERATIVE_FEATURE:?}"
    );
    assert!(
        ctx.features().contains(wgpu::Features::SHADER_F16),
        "cooperative adapter without shader-f16"
    );
    assert!(
        square_f16(ctx, Scalar::F32).is_some(),
        "no square f16*f16->f32 configuration in {names:?}"
    );
}

/// WGSL for `out[M,N] = a[M,K] * w[N,K]^T` with S x S tiles, one subgroup of
/// `wg` invocations, K/S steps: A row-major (`coopLoadT`), the [N, K] weight
/// read column-major as the K x N operand B (`coopLoad`), C stored
/// row-major (`coopStoreT`). `cr` is the accumulator's WGSL type.
fn gemm_wgsl(s: u32, k: u32, wg: u32, cr: &str) -> String {
    // naga 30's SPIR-V writer panics ("Expression [N] is not cached") on an
    // inline index inside a coopLoad's `&buf[...]`: offsets go in `let`s.
    format!(
        "enable f16;
enable wgpu_cooperative_matrix;

@group(0) @binding(0) var<storage, read> a: array<f16>;
@group(0) @binding(1) var<storage, read> w: array<f16>;
@group(0) @binding(2) var<storage, read_write> out: array<{cr}>;

@compute @workgroup_size({wg})
fn main() {{
    var acc = coop_mat{s}x{s}<{cr}, C>();
    for (var k0 = 0u; k0 < {k}u; k0 += {s}u) {{
        let ak = k0;
        let wk = k0;
        let x = coopLoadT<coop_mat{s}x{s}<f16, A>>(&a[ak], {k}u);
        let y = coopLoad<coop_mat{s}x{s}<f16, B>>(&w[wk], {k}u);
        acc = coopMultiplyAdd(x, y, acc);
    }}
    coopStoreT(acc, &out[0], {s}u);
}}
"
    )
}

/// Small multiples of 1/2 in [-2, 2]: every product and every sum of the
/// GEMM is exact in f16 and f32, so the result must match bit for bit.
fn exact_values(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| {
            let h = (i.wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) >> 7;
            (h % 9) as f32 * 0.5 - 2.0
        })
        .collect()
}

/// Run the cooperative GEMM for configuration `p` on [S, 2S] x [S, 2S]^T
/// (two K steps) and return (GPU, CPU reference).
fn run_gemm(ctx: &Context, p: Coop) -> ewam::Result<(Vec<f32>, Vec<f32>)> {
    let s = p.m_size as usize;
    let k = 2 * s;
    let (cr, dtype) = match p.cr_type {
        Scalar::F16 => ("f16", Dtype::F16),
        _ => ("f32", Dtype::F32),
    };
    let a = exact_values(s * k, 1);
    let w = exact_values(s * k, 2);
    let want: Vec<f32> = (0..s * s)
        .map(|ij| {
            (0..k)
                .map(|kk| a[ij / s * k + kk] * w[ij % s * k + kk])
                .sum()
        })
        .collect();
    let ta = ctx.upload("a", &[s, k], Dtype::F16, &a)?;
    let tw = ctx.upload("w", &[s, k], Dtype::F16, &w)?;
    let to = ctx.zeros("out", &[s, s], dtype)?;
    let wg = ctx.adapter_info().subgroup_max_size.max(1);
    let src = gemm_wgsl(p.m_size, k as u32, wg, cr);
    let device = ctx.device();
    let label = format!("coop gemm {}", describe_cooperative(&p));
    let pipeline = scoped(device, &label, || {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(&label),
            source: wgpu::ShaderSource::Wgsl(src.as_str().into()),
        });
        device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&label),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
    })?;
    let bind = scoped(device, &label, || {
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&label),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &[entry(0, &ta), entry(1, &tw), entry(2, &to)],
        })
    })?;
    let mut enc = ctx.encoder(&label);
    {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(&label),
            timestamp_writes: None,
        });
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(1, 1, 1);
    }
    ctx.submit_wait(&label, enc)?;
    Ok((ctx.download(&to)?, want))
}

fn entry(binding: u32, t: &ewam::tensor::Tensor) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry {
        binding,
        resource: t.buffer.as_entire_binding(),
    }
}

fn check_gemm(cr: Scalar) {
    let Some(ctx) = coop_ctx() else { return };
    let Some(p) = square_f16(ctx, cr) else {
        let reason = format!("no square f16*f16->{cr:?} configuration");
        if cr == Scalar::F32 {
            // f32 accumulation is the one the engine needs: required.
            common::skip_unless_required(REQUIRE, &reason);
        } else {
            // Optional everywhere (Metal has f32 only).
            let _ = writeln!(std::io::stderr(), "{reason}: f16 accumulation not checked");
        }
        return;
    };
    let (got, want) =
        run_gemm(ctx, p).unwrap_or_else(|e| panic!("{}: {e}", describe_cooperative(&p)));
    assert_eq!(got.len(), want.len());
    // Exact: equal values (a zero's sign may differ, nothing else).
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(
            g == w,
            "{}: out[{i}] = {g}, CPU {w}",
            describe_cooperative(&p)
        );
    }
}

#[test]
fn gemm_f16_to_f32_matches_the_cpu_exactly() {
    check_gemm(Scalar::F32);
}

#[test]
fn gemm_f16_to_f16_matches_the_cpu_exactly() {
    check_gemm(Scalar::F16);
}
