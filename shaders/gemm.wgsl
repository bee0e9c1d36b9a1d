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
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/rows.wgsl and
// common/gemm_io.wgsl (parameter block, bindings 0..7, epilogue, the W_DT,
// B_DT, GW_DT and EPI overrides).

// x rows and W as 16-byte words (vec4 loads).
@group(0) @binding(1) var<storage, read> xv: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wv: array<vec4<u32>>;

override TM: u32 = 4u;
override TN: u32 = 4u;
override WG_M: u32 = 16u;
override WG_N: u32 = 16u;
override BK: u32 = 16u;
override VEC: bool = true;

const MAX_T: u32 = 8u;

// Scalar-load views of x and W for the VEC = false path.
@group(0) @binding(8) var<storage, read> xs: array<f32>;
@group(0) @binding(9) var<storage, read> ws: array<u32>;

var<workgroup> xt: array<f32, BK * WG_M * TM>;
var<workgroup> wt: array<f32, BK * WG_N * TN>;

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
