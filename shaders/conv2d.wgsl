// 2-D convolution of a batch of NCHW frames as an implicit GEMM, tiled
// through workgroup memory (the GPU path); the contract (math, layouts,
// overrides, bindings) is common/conv_io.wgsl's.
//
// Each 16 x 16 workgroup computes a BM x BN = 64 x 64 tile of one frame's
// output (workgroup (x, y, z): pixels x*64.., channels y*64.., frame z), K
// staged through workgroup memory BK = 16 at a time; each thread keeps a
// 4 x 4 register tile (channels ty + 16i, pixels tx + 16j). f32
// accumulation. Each thread's output pixel of the B load is decomposed once.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/conv_io.wgsl.

const TM: u32 = 4u;
const TN: u32 = 4u;
const WG_M: u32 = 16u;
const WG_N: u32 = 16u;
const BM: u32 = 64u;   // WG_M * TM
const BN: u32 = 64u;   // WG_N * TN
const BK: u32 = 16u;

var<workgroup> at: array<f32, BK * BM>;  // at[k * BM + m]: weights
var<workgroup> bt: array<f32, BK * BN>;  // bt[k * BN + n]: im2col of x

@compute @workgroup_size(16, 16, 1)
fn conv2d(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
) {
    let tx = lid.x;
    let ty = lid.y;
    let li = ty * WG_N + tx;
    let n0 = wid.x * BN;
    let m0 = wid.y * BM;
    let xb = p.x_off + wid.z * p.x_fs;

    // B load: this thread's pixel column ln, K rows lk + 4j (j < 4).
    let ln = li % BN;
    let lk = li / BN;
    let n = n0 + ln;
    let n_ok = n < p.npix;
    let c = corner(n);
    // A load: this thread's K column ak, channel rows am + 16i (i < 4).
    let ak = li % BK;
    let am = li / BK;

    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        for (var i = 0u; i < 4u; i++) {
            let m = am + 16u * i;
            let co = m0 + m;
            var v = 0.0;
            if (co < p.cout) { v = w_elem(co, k0 + ak); }
            at[ak * BM + m] = v;
        }
        for (var j = 0u; j < 4u; j++) {
            let kr = lk + 4u * j;
            var v = 0.0;
            if (n_ok) { v = x_elem(xb, c, k0 + kr); }
            bt[kr * BN + ln] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let bv = vec4<f32>(
                bt[kk * BN + tx],
                bt[kk * BN + tx + 16u],
                bt[kk * BN + tx + 32u],
                bt[kk * BN + tx + 48u],
            );
            for (var i = 0u; i < TM; i++) {
                acc[i] += at[kk * BM + ty + 16u * i] * bv;
            }
        }
        workgroupBarrier();
    }

    let yb = p.y_off + wid.z * p.y_fs;
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < TN; j++) {
            store_out(yb, m0 + ty + 16u * i, n0 + tx + 16u * j, acc[i][j]);
        }
    }
}
