// 2-D convolution as an implicit GEMM for adapters with subgroups of at
// least 8 lanes, chosen on software adapters (llvmpipe), where a workgroup
// runs on one core with SIMD across invocations and every memory load is a
// gather, so workgroup-memory tiles buy nothing (the GEMM's finding,
// gemm_subgroup.wgsl). The contract is common/conv_io.wgsl's.
//
// A workgroup of WG lanes covers 8 output channels (wid.y * 8..) and
// 2 * WG pixels of one frame (wid.z): lane l owns pixels n_a = wid.x*2WG + l
// and n_b = n_a + WG and keeps an 8 x 2 register tile. Per K-step of 8,
// lane l loads the 8 weights of channel row l % 8 (two vec4) and the 16
// im2col values of its two pixels; subgroupBroadcast hands each row's
// weights to every lane: 8 + 16 loads for 128 multiply-adds. A K tail
// (K % 8 != 0) reads zeros. Out-of-range lanes compute on clamped rows and
// pixels and store nothing.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/conv_io.wgsl.

override WG: u32 = 64u;

var<private> c: array<f32, 16>;

fn acc_row(i: u32, a0: vec4<f32>, a1: vec4<f32>, xa0: vec4<f32>, xa1: vec4<f32>, xb0: vec4<f32>, xb1: vec4<f32>) {
    c[i] += dot(a0, xa0) + dot(a1, xa1);
    c[i + 8u] += dot(a0, xb0) + dot(a1, xb1);
}

// The 8 im2col values k .. k + 8 of one pixel, as two vec4.
fn x8(xb: u32, cn: vec2<i32>, ok: bool, k: u32) -> array<vec4<f32>, 2> {
    if (!ok) { return array(vec4<f32>(0.0), vec4<f32>(0.0)); }
    return array(
        vec4(x_elem(xb, cn, k), x_elem(xb, cn, k + 1u), x_elem(xb, cn, k + 2u), x_elem(xb, cn, k + 3u)),
        vec4(x_elem(xb, cn, k + 4u), x_elem(xb, cn, k + 5u), x_elem(xb, cn, k + 6u), x_elem(xb, cn, k + 7u)),
    );
}

@compute @workgroup_size(WG, 1, 1)
fn conv2d_subgroup(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) sl: u32,
) {
    let n_a = wid.x * WG * 2u + lid.x;
    let n_b = n_a + WG;
    let m0 = wid.y * 8u;
    let xb = p.x_off + wid.z * p.x_fs;
    let ca = corner(n_a);
    let cb = corner(n_b);
    let ok_a = n_a < p.npix;
    let ok_b = n_b < p.npix;
    let co = min(m0 + sl % 8u, p.cout - 1u);
    for (var k = 0u; k < p.k; k += 8u) {
        let w0 = vec4(w_elem(co, k), w_elem(co, k + 1u), w_elem(co, k + 2u), w_elem(co, k + 3u));
        let w1 = vec4(w_elem(co, k + 4u), w_elem(co, k + 5u), w_elem(co, k + 6u), w_elem(co, k + 7u));
        let xa = x8(xb, ca, ok_a, k);
        let xbv = x8(xb, cb, ok_b, k);
        let xa0 = xa[0];
        let xa1 = xa[1];
        let xb0 = xbv[0];
        let xb1 = xbv[1];
        acc_row(0u, subgroupBroadcast(w0, 0u), subgroupBroadcast(w1, 0u), xa0, xa1, xb0, xb1);
        acc_row(1u, subgroupBroadcast(w0, 1u), subgroupBroadcast(w1, 1u), xa0, xa1, xb0, xb1);
        acc_row(2u, subgroupBroadcast(w0, 2u), subgroupBroadcast(w1, 2u), xa0, xa1, xb0, xb1);
        acc_row(3u, subgroupBroadcast(w0, 3u), subgroupBroadcast(w1, 3u), xa0, xa1, xb0, xb1);
        acc_row(4u, subgroupBroadcast(w0, 4u), subgroupBroadcast(w1, 4u), xa0, xa1, xb0, xb1);
        acc_row(5u, subgroupBroadcast(w0, 5u), subgroupBroadcast(w1, 5u), xa0, xa1, xb0, xb1);
        acc_row(6u, subgroupBroadcast(w0, 6u), subgroupBroadcast(w1, 6u), xa0, xa1, xb0, xb1);
        acc_row(7u, subgroupBroadcast(w0, 7u), subgroupBroadcast(w1, 7u), xa0, xa1, xb0, xb1);
    }
    // Constant register indices keep c in registers.
    let yb = p.y_off + wid.z * p.y_fs;
    store_out(yb, m0 + 0u, n_a, c[0]);
    store_out(yb, m0 + 1u, n_a, c[1]);
    store_out(yb, m0 + 2u, n_a, c[2]);
    store_out(yb, m0 + 3u, n_a, c[3]);
    store_out(yb, m0 + 4u, n_a, c[4]);
    store_out(yb, m0 + 5u, n_a, c[5]);
    store_out(yb, m0 + 6u, n_a, c[6]);
    store_out(yb, m0 + 7u, n_a, c[7]);
    store_out(yb, m0 + 0u, n_b, c[8]);
    store_out(yb, m0 + 1u, n_b, c[9]);
    store_out(yb, m0 + 2u, n_b, c[10]);
    store_out(yb, m0 + 3u, n_b, c[11]);
    store_out(yb, m0 + 4u, n_b, c[12]);
    store_out(yb, m0 + 5u, n_b, c[13]);
    store_out(yb, m0 + 6u, n_b, c[14]);
    store_out(yb, m0 + 7u, n_b, c[15]);
}
