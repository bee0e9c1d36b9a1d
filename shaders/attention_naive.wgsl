// Naive masked attention, the baseline the fused kernel is measured against:
// materialise the dense score matrix S[h, i, j] for every query row i and
// key row j (masked pairs set to -inf, but still computed), softmax each row
// in place, then O = P V. Q/K/V are f32 rows of heads * D at a row stride.
//
// Entry points, one dispatch each: scores, softmax_rows, pv.

struct Params {
    nq: u32,
    nk: u32,
    heads: u32,
    d: u32,
    q_ld: u32,
    k_ld: u32,
    v_off: u32,    // element offset of V row 0 (K row 0 at 0)
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> kv: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<u32>;   // [nq, nk], 1 = visible
@group(0) @binding(4) var<storage, read_write> s: array<f32>; // [heads, nq, nk]
@group(0) @binding(5) var<storage, read_write> o: array<f32>; // [nq, heads * d]

@compute @workgroup_size(64, 1, 1)
fn scores(@builtin(global_invocation_id) g: vec3<u32>) {
    let j = g.x;
    let i = g.y;
    let h = g.z;
    if (j >= p.nk || i >= p.nq) { return; }
    var acc = 0.0;
    for (var d = 0u; d < p.d; d++) {
        acc += q[i * p.q_ld + h * p.d + d] * kv[j * p.k_ld + h * p.d + d];
    }
    let visible = mask[i * p.nk + j] != 0u;
    s[(h * p.nq + i) * p.nk + j] = select(-1.0e30, acc * p.scale, visible);
}

@compute @workgroup_size(64, 1, 1)
fn softmax_rows(@builtin(global_invocation_id) g: vec3<u32>) {
    let row = g.x; // h * nq + i
    if (row >= p.heads * p.nq) { return; }
    let base = row * p.nk;
    var m = -1.0e30;
    for (var j = 0u; j < p.nk; j++) { m = max(m, s[base + j]); }
    var z = 0.0;
    for (var j = 0u; j < p.nk; j++) {
        let e = select(0.0, exp(s[base + j] - m), s[base + j] > -1.0e29);
        s[base + j] = e;
        z += e;
    }
    let inv = select(0.0, 1.0 / z, z > 0.0);
    for (var j = 0u; j < p.nk; j++) { s[base + j] *= inv; }
}

@compute @workgroup_size(64, 1, 1)
fn pv(@builtin(global_invocation_id) g: vec3<u32>) {
    let c = g.x; // h * d + dd
    let i = g.y;
    if (c >= p.heads * p.d || i >= p.nq) { return; }
    let h = c / p.d;
    var acc = 0.0;
    for (var j = 0u; j < p.nk; j++) {
        acc += s[(h * p.nq + i) * p.nk + j] * kv[p.v_off + j * p.k_ld + c];
    }
    o[i * p.heads * p.d + c] = acc;
}
