// GEMM  y[m, n] (op)= epilogue(x[m, :] . W[n, :] + b[n])
//
// x: f32 activations [M, K] (row-major, rows addressed through a grouped row map)
// W: weights [N, K] in PyTorch [out, in] layout, stored f32, f16 or bf16 and
//    bound as raw u32 words; f16 is decoded with unpack2x16float (no shader-f16
//    needed) and bf16 with bitcast<f32>(u32 << 16).
// Accumulation is f32. Each workgroup computes a BM x BN tile of y
// (BM = WG_M * TM, BN = WG_N * TN) over K-steps of BK, staging x and W tiles in
// workgroup memory; each thread keeps a TM x TN register tile.
//
// Two load paths, chosen by the override VEC:
//   true  - vec4 global loads (needs K % 4 == 0 for f32 W, K % 8 == 0 for
//           f16/bf16 W, and 4/8-aligned element offsets and row strides);
//   false - scalar loads, any K.
// Both views of x (bindings 1 and 8) and of W (2 and 9) are bound to the same
// buffers by the launcher.
//
// Epilogue bits (override EPI), applied in this order:
//   1 bias, 2 GELU(tanh), 4 SiLU, 8 gated residual  y += g * v,
//   16 residual  y += v.
// The gate is g[m, n] = gw[n] (weight dtype GW_DT, bit 32 of EPI) + gt[slot[m], n]:
// per-token modulation gates are a block's modulation row plus the token's
// time-embedding row.

override TM: u32 = 4u;
override TN: u32 = 4u;
override WG_M: u32 = 16u;
override WG_N: u32 = 16u;
override BK: u32 = 16u;
// Storage type of W, bias and the gate weight: 0 f32, 1 f16, 2 bf16.
override W_DT: u32 = 0u;
override B_DT: u32 = 0u;
override GW_DT: u32 = 0u;
override EPI: u32 = 0u;
override VEC: bool = true;

const MAX_T: u32 = 8u;

struct Params {
    m: u32,          // rows of this GEMM
    n: u32,          // columns computed by this dispatch
    k: u32,
    n_base: u32,     // global column of this dispatch's column 0 (bias, gate, y)
    x_off: u32,      // element offset of x row 0
    x_ld: u32,       // elements between consecutive x rows
    x_grp: u32,      // rows per group of the row map
    x_gstride: u32,  // physical rows between groups
    y_off: u32,
    y_ld: u32,
    y_grp: u32,
    y_gstride: u32,
    w_off: u32,      // element offset of W row 0 of this dispatch in its binding
    b_off: u32,
    gw_off: u32,
    gt_off: u32,     // element offset of gate-table row 0
    gt_ld: u32,      // elements per gate-table row
    slot_off: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read> gw: array<u32>;
@group(0) @binding(6) var<storage, read> gt: array<f32>;
@group(0) @binding(7) var<storage, read> slot: array<u32>;
// Scalar-load views of x and W for the VEC = false path.
@group(0) @binding(8) var<storage, read> xs: array<f32>;
@group(0) @binding(9) var<storage, read> ws: array<u32>;

var<workgroup> xt: array<f32, BK * WG_M * TM>;
var<workgroup> wt: array<f32, BK * WG_N * TN>;

// Element i of a buffer of the given storage type, from its u32 word.
fn decode(word: u32, i: u32, dt: u32) -> f32 {
    if (dt == 0u) { return bitcast<f32>(word); }
    if (dt == 1u) { return unpack2x16float(word)[i & 1u]; }
    return bitcast<f32>(select(word << 16u, word & 0xffff0000u, (i & 1u) == 1u));
}
fn word_of(i: u32, dt: u32) -> u32 { return select(i >> 1u, i, dt == 0u); }

fn x_row(r: u32) -> u32 {
    return p.x_off + ((r / p.x_grp) * p.x_gstride + r % p.x_grp) * p.x_ld;
}
fn y_row(r: u32) -> u32 {
    return p.y_off + ((r / p.y_grp) * p.y_gstride + r % p.y_grp) * p.y_ld;
}

fn gelu(v: f32) -> f32 {
    let c = 0.7978845608028654; // sqrt(2 / pi)
    let u = c * (v + 0.044715 * v * v * v);
    // tanh written via exp of a non-positive argument: no overflow for large |u|.
    let e = exp(-2.0 * abs(u));
    let t = sign(u) * (1.0 - e) / (1.0 + e);
    return 0.5 * v * (1.0 + t);
}

// Workgroup-tile origin: workgroup (x, y) covers columns x*BN.., rows y*BM...
fn load_tile_vec(li: u32, m0: u32, n0: u32, k0: u32) {
    let bm = WG_M * TM;
    let bn = WG_N * TN;
    let nthreads = WG_M * WG_N;
    let kv = BK / 4u;
    for (var v = li; v < bm * kv; v += nthreads) {
        let r = v / kv;
        let c = (v % kv) * 4u;
        var val = vec4<f32>(0.0);
        if (m0 + r < p.m && k0 + c < p.k) {
            val = xv[(x_row(m0 + r) + k0 + c) / 4u];
        }
        let base = c * bm + r;
        xt[base] = val.x;
        xt[base + bm] = val.y;
        xt[base + 2u * bm] = val.z;
        xt[base + 3u * bm] = val.w;
    }
    if (W_DT == 0u) {
        for (var v = li; v < bn * kv; v += nthreads) {
            let r = v / kv;
            let c = (v % kv) * 4u;
            var val = vec4<f32>(0.0);
            if (n0 + r < p.n && k0 + c < p.k) {
                val = bitcast<vec4<f32>>(wv[(p.w_off + (n0 + r) * p.k + k0 + c) / 4u]);
            }
            let base = c * bn + r;
            wt[base] = val.x;
            wt[base + bn] = val.y;
            wt[base + 2u * bn] = val.z;
            wt[base + 3u * bn] = val.w;
        }
    } else {
        // 8 half-precision weights per vec4<u32>.
        let kh = BK / 8u;
        for (var v = li; v < bn * kh; v += nthreads) {
            let r = v / kh;
            let c = (v % kh) * 8u;
            var q = vec4<u32>(0u);
            if (n0 + r < p.n && k0 + c < p.k) {
                q = wv[(p.w_off + (n0 + r) * p.k + k0 + c) / 8u];
            }
            let base = c * bn + r;
            for (var j = 0u; j < 4u; j++) {
                wt[base + (2u * j) * bn] = decode(q[j], 0u, W_DT);
                wt[base + (2u * j + 1u) * bn] = decode(q[j], 1u, W_DT);
            }
        }
    }
}

fn load_tile_scalar(li: u32, m0: u32, n0: u32, k0: u32) {
    let bm = WG_M * TM;
    let bn = WG_N * TN;
    let nthreads = WG_M * WG_N;
    for (var v = li; v < bm * BK; v += nthreads) {
        let r = v / BK;
        let c = v % BK;
        var val = 0.0;
        if (m0 + r < p.m && k0 + c < p.k) {
            val = xs[x_row(m0 + r) + k0 + c];
        }
        xt[c * bm + r] = val;
    }
    for (var v = li; v < bn * BK; v += nthreads) {
        let r = v / BK;
        let c = v % BK;
        var val = 0.0;
        if (n0 + r < p.n && k0 + c < p.k) {
            let e = p.w_off + (n0 + r) * p.k + k0 + c;
            val = decode(ws[word_of(e, W_DT)], e, W_DT);
        }
        wt[c * bn + r] = val;
    }
}

fn epilogue_store(m: u32, nl: u32, acc: f32) {
    let n = p.n_base + nl;
    var v = acc;
    if ((EPI & 1u) != 0u) {
        let e = p.b_off + n;
        v += decode(bias[word_of(e, B_DT)], e, B_DT);
    }
    if ((EPI & 2u) != 0u) { v = gelu(v); }
    if ((EPI & 4u) != 0u) { v = v / (1.0 + exp(-v)); }
    let dst = y_row(m) + n;
    if ((EPI & 8u) != 0u) {
        var g = gt[p.gt_off + slot[p.slot_off + m] * p.gt_ld + n];
        if ((EPI & 32u) != 0u) {
            let e = p.gw_off + n;
            g += decode(gw[word_of(e, GW_DT)], e, GW_DT);
        }
        v = y[dst] + g * v;
    } else if ((EPI & 16u) != 0u) {
        v = y[dst] + v;
    }
    y[dst] = v;
}

@compute @workgroup_size(WG_N, WG_M, 1)
fn gemm(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let li = lid.y * WG_N + lid.x;
    let m0 = wid.y * WG_M * TM;
    let n0 = wid.x * WG_N * TN;
    let bm = WG_M * TM;
    let bn = WG_N * TN;
    var acc: array<array<f32, MAX_T>, MAX_T>;
    for (var i = 0u; i < TM; i++) {
        for (var j = 0u; j < TN; j++) { acc[i][j] = 0.0; }
    }
    var a: array<f32, MAX_T>;
    var b: array<f32, MAX_T>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        if (VEC) {
            load_tile_vec(li, m0, n0, k0);
        } else {
            load_tile_scalar(li, m0, n0, k0);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            for (var i = 0u; i < TM; i++) { a[i] = xt[kk * bm + lid.y + i * WG_M]; }
            for (var j = 0u; j < TN; j++) { b[j] = wt[kk * bn + lid.x + j * WG_N]; }
            for (var i = 0u; i < TM; i++) {
                for (var j = 0u; j < TN; j++) { acc[i][j] = fma(a[i], b[j], acc[i][j]); }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < TM; i++) {
        let m = m0 + lid.y + i * WG_M;
        if (m >= p.m) { continue; }
        for (var j = 0u; j < TN; j++) {
            let nl = n0 + lid.x + j * WG_N;
            if (nl < p.n) { epilogue_store(m, nl, acc[i][j]); }
        }
    }
}
