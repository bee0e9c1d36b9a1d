// GEMM for adapters with subgroups of at least 8 lanes:
//   y[m, n] (op)= epilogue(x[m, :] . W[n, :] + b[n])
// with the same parameters, bindings and epilogues as gemm.wgsl: both take
// them from the prelude common/decode.wgsl, common/rows.wgsl and
// common/gemm_io.wgsl (kernels/shaders.rs).
//
// Software adapters (llvmpipe) run a workgroup on one core with SIMD across
// invocations, and every memory load, uniform or not, costs a gather. This
// kernel amortises loads with register broadcasts instead of workgroup
// memory: lane l of each subgroup loads x row m0 + (l % 8) once per 8-wide
// K-step, and subgroupBroadcast hands each of the 8 rows to every lane. Each
// lane owns two columns of W (n and n + WG) and keeps an 8 x 2 register tile,
// so one K-step costs 2 x-loads + 2-4 W-loads for 128 multiply-adds.
// Needs K % 8 == 0; the launcher falls back to gemm.wgsl otherwise.

// x rows and W as 16-byte words (vec4 loads).
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<u32>>;

override WG: u32 = 64u;

// Eight consecutive weights of row n starting at element k, as two vec4.
fn load_w8(n: u32, k: u32) -> array<vec4<f32>, 2> {
    let e = p.w_off + n * p.k + k;
    if (W_DT == 0u) {
        return array(bitcast<vec4<f32>>(wv[e / 4u]), bitcast<vec4<f32>>(wv[e / 4u + 1u]));
    }
    let q = wv[e / 8u];
    return array(
        vec4(decode(q.x, 0u, W_DT), decode(q.x, 1u, W_DT), decode(q.y, 0u, W_DT), decode(q.y, 1u, W_DT)),
        vec4(decode(q.z, 0u, W_DT), decode(q.z, 1u, W_DT), decode(q.w, 0u, W_DT), decode(q.w, 1u, W_DT)),
    );
}

var<private> c: array<f32, 16>;

fn acc_row(i: u32, a0: vec4<f32>, a1: vec4<f32>, w0a: vec4<f32>, w0b: vec4<f32>, w1a: vec4<f32>, w1b: vec4<f32>) {
    c[i] += dot(a0, w0a) + dot(a1, w0b);
    c[i + 8u] += dot(a0, w1a) + dot(a1, w1b);
}

@compute @workgroup_size(WG, 1, 1)
fn gemm_subgroup(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) sl: u32,
) {
    let n_a = wid.x * WG * 2u + lid.x;
    let n_b = n_a + WG;
    let m0 = wid.y * 8u;
    // Out-of-range lanes read a valid row/column and discard the result.
    let wn_a = min(n_a, p.n - 1u);
    let wn_b = min(n_b, p.n - 1u);
    let xrow = x_row(min(m0 + sl % 8u, p.m - 1u));
    for (var k = 0u; k < p.k; k += 8u) {
        let xa = xv[(xrow + k) / 4u];
        let xb = xv[(xrow + k) / 4u + 1u];
        let w0 = load_w8(wn_a, k);
        let w1 = load_w8(wn_b, k);
        let w0a = w0[0];
        let w0b = w0[1];
        let w1a = w1[0];
        let w1b = w1[1];
        acc_row(0u, subgroupBroadcast(xa, 0u), subgroupBroadcast(xb, 0u), w0a, w0b, w1a, w1b);
        acc_row(1u, subgroupBroadcast(xa, 1u), subgroupBroadcast(xb, 1u), w0a, w0b, w1a, w1b);
        acc_row(2u, subgroupBroadcast(xa, 2u), subgroupBroadcast(xb, 2u), w0a, w0b, w1a, w1b);
        acc_row(3u, subgroupBroadcast(xa, 3u), subgroupBroadcast(xb, 3u), w0a, w0b, w1a, w1b);
        acc_row(4u, subgroupBroadcast(xa, 4u), subgroupBroadcast(xb, 4u), w0a, w0b, w1a, w1b);
        acc_row(5u, subgroupBroadcast(xa, 5u), subgroupBroadcast(xb, 5u), w0a, w0b, w1a, w1b);
        acc_row(6u, subgroupBroadcast(xa, 6u), subgroupBroadcast(xb, 6u), w0a, w0b, w1a, w1b);
        acc_row(7u, subgroupBroadcast(xa, 7u), subgroupBroadcast(xb, 7u), w0a, w0b, w1a, w1b);
    }
    // Constant register indices keep c in registers.
    store2(m0 + 0u, n_a, n_b, c[0], c[8]);
    store2(m0 + 1u, n_a, n_b, c[1], c[9]);
    store2(m0 + 2u, n_a, n_b, c[2], c[10]);
    store2(m0 + 3u, n_a, n_b, c[3], c[11]);
    store2(m0 + 4u, n_a, n_b, c[4], c[12]);
    store2(m0 + 5u, n_a, n_b, c[5], c[13]);
    store2(m0 + 6u, n_a, n_b, c[6], c[14]);
    store2(m0 + 7u, n_a, n_b, c[7], c[15]);
}

fn store2(m: u32, n_a: u32, n_b: u32, va: f32, vb: f32) {
    if (m >= p.m) { return; }
    if (n_a < p.n) { epilogue_store(m, n_a, va); }
    if (n_b < p.n) { epilogue_store(m, n_b, vb); }
}
