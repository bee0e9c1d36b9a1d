// 2-D convolution as an implicit GEMM for adapters with subgroups of at
// least 8 lanes, chosen on software adapters (llvmpipe), where a workgroup
// runs on one core with SIMD across invocations and every memory load is a
// gather, so workgroup-memory tiles buy nothing (the GEMM's finding,
// gemm_subgroup.wgsl). The contract is common/conv_io.wgsl's.
//
// A workgroup of WG lanes covers 8 output channels (wid.y * 8..) and
// 2 * WG pixels of one frame (wid.z): lane l owns pixels n_a = wid.x*2WG + l
// and n_b = n_a + WG and keeps an 8 x 2 register tile. K runs as input
// channels ci (outer) times kernel taps r = ky*KW + kx (inner, KH*KW <= 9
// constant steps): each lane works out once, before the K loop, the offset
// of each tap's input pixel inside a channel plane and whether it is inside
// the frame (else it reads a valid element and multiplies it by 0), so the
// inner step is one weight load (channel row l % 8), two x loads, eight
// subgroupBroadcasts of the weight and 16 multiply-adds, with no index
// arithmetic. Out-of-range lanes compute on a clamped row and masked
// pixels and store nothing.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/conv_io.wgsl.

override WG: u32 = 64u;

const MAX_TAPS: u32 = 9u;   // KH * KW <= 9 (3x3)

var<private> c: array<f32, 16>;
var<private> off_a: array<u32, MAX_TAPS>;
var<private> off_b: array<u32, MAX_TAPS>;
var<private> m_a: array<f32, MAX_TAPS>;
var<private> m_b: array<f32, MAX_TAPS>;

fn acc8(wv: f32, xa: f32, xb: f32) {
    var w = subgroupBroadcast(wv, 0u);
    c[0] += w * xa; c[8] += w * xb;
    w = subgroupBroadcast(wv, 1u);
    c[1] += w * xa; c[9] += w * xb;
    w = subgroupBroadcast(wv, 2u);
    c[2] += w * xa; c[10] += w * xb;
    w = subgroupBroadcast(wv, 3u);
    c[3] += w * xa; c[11] += w * xb;
    w = subgroupBroadcast(wv, 4u);
    c[4] += w * xa; c[12] += w * xb;
    w = subgroupBroadcast(wv, 5u);
    c[5] += w * xa; c[13] += w * xb;
    w = subgroupBroadcast(wv, 6u);
    c[6] += w * xa; c[14] += w * xb;
    w = subgroupBroadcast(wv, 7u);
    c[7] += w * xa; c[15] += w * xb;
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
    let taps = KH * KW;
    for (var r = 0u; r < taps; r++) {
        let dy = i32(r / KW);
        let dx = i32(r % KW);
        let ya = ca.x + dy;
        let xa = ca.y + dx;
        let ok_a = n_a < p.npix && ya >= 0 && ya < i32(p.h) && xa >= 0 && xa < i32(p.w);
        off_a[r] = select(0u, u32(ya) * p.w + u32(xa), ok_a);
        m_a[r] = select(0.0, 1.0, ok_a);
        let yb = cb.x + dy;
        let xbb = cb.y + dx;
        let ok_b = n_b < p.npix && yb >= 0 && yb < i32(p.h) && xbb >= 0 && xbb < i32(p.w);
        off_b[r] = select(0u, u32(yb) * p.w + u32(xbb), ok_b);
        m_b[r] = select(0.0, 1.0, ok_b);
    }
    let co = min(m0 + sl % 8u, p.cout - 1u);
    let plane = p.h * p.w;
    for (var ci = 0u; ci < p.cin; ci++) {
        let xc = xb + ci * plane;
        let wc = p.w_off + co * p.w_cs + ci * p.w_is;
        for (var r = 0u; r < taps; r++) {
            let wv = w_at(wc + r);
            acc8(wv, x[xc + off_a[r]] * m_a[r], x[xc + off_b[r]] * m_b[r]);
        }
    }
    // Constant register indices keep c in registers.
    let yo = p.y_off + wid.z * p.y_fs;
    store_out(yo, m0 + 0u, n_a, c[0]);
    store_out(yo, m0 + 1u, n_a, c[1]);
    store_out(yo, m0 + 2u, n_a, c[2]);
    store_out(yo, m0 + 3u, n_a, c[3]);
    store_out(yo, m0 + 4u, n_a, c[4]);
    store_out(yo, m0 + 5u, n_a, c[5]);
    store_out(yo, m0 + 6u, n_a, c[6]);
    store_out(yo, m0 + 7u, n_a, c[7]);
    store_out(yo, m0 + 0u, n_b, c[8]);
    store_out(yo, m0 + 1u, n_b, c[9]);
    store_out(yo, m0 + 2u, n_b, c[10]);
    store_out(yo, m0 + 3u, n_b, c[11]);
    store_out(yo, m0 + 4u, n_b, c[12]);
    store_out(yo, m0 + 5u, n_b, c[13]);
    store_out(yo, m0 + 6u, n_b, c[14]);
    store_out(yo, m0 + 7u, n_b, c[15]);
}
