// Segmented, block-skipping flash attention with per-source telemetry.
//
// One workgroup computes one (query tile, head): up to BQ query rows against
// the key tiles listed for that query tile, with an online softmax (f32
// running max and sum, f32 accumulation) and never materialising scores
// beyond one BQ x BK tile. The host builds the lists (kernels/attention.rs):
// a key tile appears in a query tile's list only if the visibility table lets
// that query segment see that key segment, so hidden (query tile, key tile)
// pairs are never loaded.
//
// Buffers ("inputs") 0..4 hold Q/K/V rows of the streams (fresh fused qkv
// buffers, per-layer caches, injected K/V); every tile names its input and
// element bases. Row j, head h of a tile lives at base + j * ld + h * D.
//
// Telemetry (TELEMETRY): for query tiles with a telemetry index, the softmax
// mass of each row on each key source (0 vl_text, 1 vl_image, 2 condition,
// 3 future, 4 action) is tracked alongside the output - rescaled by the same
// exp(m_old - m_new) as the accumulator - then summed over the tile's rows
// and written per (tile, head).
//
// Interventions: query tiles flagged as action queries skip key tiles whose
// source bit is set in p.hide_mask, and read key tiles of source
// a source whose bit is set in p.inject_mask from input 4 (injected K/V)
// instead.
//
// Prelude (kernels/shaders.rs): common/attention_io.wgsl (tile-list layout,
// parameter block, bindings, input loaders).

override D: u32 = 64u;          // head_dim, multiple of 8, <= 128
override KV_F16: bool = false;  // K/V inputs stored as packed f16
override TELEMETRY: bool = false;

const BQ: u32 = 16u;
const BK: u32 = 16u;
const WG: u32 = 64u;            // 4 threads per query row

var<workgroup> qs: array<vec4<f32>, BQ * D / 4u>;
var<workgroup> ks: array<vec4<f32>, BK * D / 4u>;
var<workgroup> vs: array<vec4<f32>, BK * D / 4u>;
var<workgroup> ps: array<f32, BQ * BK>;
var<workgroup> red: array<f32, BQ * 5u>;

@compute @workgroup_size(WG, 1, 1)
fn attention(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let qt = wid.x;
    let h = wid.y;
    if (qt >= p.n_qtiles) { return; }
    let qb = qt * QT;
    let q_input = qtiles[qb];
    let q_base = qtiles[qb + 1u];
    let q_ld = qtiles[qb + 2u];
    let nq = qtiles[qb + 3u];
    let o_base = qtiles[qb + 4u];
    let o_ld = qtiles[qb + 5u];
    let kv_begin = qtiles[qb + 6u];
    let kv_end = qtiles[qb + 7u];
    let tel_index = qtiles[qb + 8u];
    let is_action = (qtiles[qb + 9u] & 1u) != 0u;
    if (nq == 0u) { return; }

    let d4 = D / 4u;
    let r = t / 4u;   // query row of this thread
    let qd = t % 4u;  // quarter of the head dims / key columns this thread owns

    // Stage the (pre-scaled) query tile; rows past nq are zero.
    for (var i = t; i < BQ * d4; i += WG) {
        let row = i / d4;
        var v = vec4<f32>(0.0);
        if (row < nq) {
            v = load4(q_input, q_base + row * q_ld + h * D + (i % d4) * 4u, false) * p.scale;
        }
        qs[i] = v;
    }

    var m = NEG;     // running max of row r (replicated in its 4 threads)
    var l = 0.0;     // running sum
    var acc: array<vec4<f32>, 8>;  // dims qd*D/4 .. +D/4 of row r
    for (var i = 0u; i < 8u; i++) { acc[i] = vec4<f32>(0.0); }
    var src: array<f32, 5>;
    for (var s = 0u; s < 5u; s++) { src[s] = 0.0; }

    for (var e = kv_begin; e < kv_end; e++) {
        let kt = key_tile(e, is_action);
        // Uniform across the workgroup: the same decision in every thread.
        if (kt.hidden) { continue; }
        let k_input = kt.input;
        let k_base = kt.k_base;
        let v_base = kt.v_base;
        let k_ld = kt.ld;
        let nk = kt.rows;
        let source = kt.source;
        let f16 = kt.f16;
        workgroupBarrier();
        for (var i = t; i < BK * d4; i += WG) {
            let row = i / d4;
            let c = (i % d4) * 4u;
            var kv = vec4<f32>(0.0);
            var vv = vec4<f32>(0.0);
            if (row < nk) {
                kv = load4(k_input, k_base + row * k_ld + h * D + c, f16);
                vv = load4(k_input, v_base + row * k_ld + h * D + c, f16);
            }
            ks[i] = kv;
            vs[i] = vv;
        }
        workgroupBarrier();

        // Scores of row r against keys qd, qd + 4, qd + 8, qd + 12: one
        // query load feeds four dot products.
        var s4 = vec4<f32>(0.0);
        for (var i = 0u; i < d4; i++) {
            let q4 = qs[r * d4 + i];
            s4 += vec4(
                dot(q4, ks[qd * d4 + i]),
                dot(q4, ks[(qd + 4u) * d4 + i]),
                dot(q4, ks[(qd + 8u) * d4 + i]),
                dot(q4, ks[(qd + 12u) * d4 + i]),
            );
        }
        for (var j = 0u; j < 4u; j++) {
            let c = qd + 4u * j;
            ps[r * BK + c] = select(NEG, s4[j], c < nk);
        }
        workgroupBarrier();

        // Every thread of row r reads the row and updates identical stats.
        var mt = NEG;
        for (var c = 0u; c < BK; c++) { mt = max(mt, ps[r * BK + c]); }
        // (BK = 16 is spelled out below.)
        let m_new = max(m, mt);
        let alpha = exp(m - m_new);
        // Probabilities of the 16 keys as four vec4 (constant indices keep
        // them in registers).
        let rb = r * BK;
        let kvalid = vec4<u32>(0u, 1u, 2u, 3u);
        let pa = select(vec4(0.0), exp(vec4(ps[rb], ps[rb + 1u], ps[rb + 2u], ps[rb + 3u]) - m_new), kvalid < vec4(nk));
        let pb = select(vec4(0.0), exp(vec4(ps[rb + 4u], ps[rb + 5u], ps[rb + 6u], ps[rb + 7u]) - m_new), kvalid + 4u < vec4(nk));
        let pc = select(vec4(0.0), exp(vec4(ps[rb + 8u], ps[rb + 9u], ps[rb + 10u], ps[rb + 11u]) - m_new), kvalid + 8u < vec4(nk));
        let pd = select(vec4(0.0), exp(vec4(ps[rb + 12u], ps[rb + 13u], ps[rb + 14u], ps[rb + 15u]) - m_new), kvalid + 12u < vec4(nk));
        let psum = dot(pa + pb + pc + pd, vec4(1.0));
        l = l * alpha + psum;
        m = m_new;
        if (TELEMETRY) {
            for (var s = 0u; s < 5u; s++) { src[s] *= alpha; }
            if (source < 5u) { src[source] += psum; }
        }
        for (var i = 0u; i < d4 / 4u; i++) {
            let dv = qd * (d4 / 4u) + i;
            acc[i] = acc[i] * alpha
                + pa.x * vs[dv] + pa.y * vs[d4 + dv] + pa.z * vs[2u * d4 + dv] + pa.w * vs[3u * d4 + dv]
                + pb.x * vs[4u * d4 + dv] + pb.y * vs[5u * d4 + dv] + pb.z * vs[6u * d4 + dv] + pb.w * vs[7u * d4 + dv]
                + pc.x * vs[8u * d4 + dv] + pc.y * vs[9u * d4 + dv] + pc.z * vs[10u * d4 + dv] + pc.w * vs[11u * d4 + dv]
                + pd.x * vs[12u * d4 + dv] + pd.y * vs[13u * d4 + dv] + pd.z * vs[14u * d4 + dv] + pd.w * vs[15u * d4 + dv];
        }
    }

    let inv = select(0.0, 1.0 / l, l > 0.0);
    if (r < nq) {
        for (var i = 0u; i < d4 / 4u; i++) {
            let d = (qd * (d4 / 4u) + i) * 4u;
            let ob = p.o_off + o_base + r * o_ld + h * D + d;
            let v = acc[i] * inv;
            o[ob] = v.x;
            o[ob + 1u] = v.y;
            o[ob + 2u] = v.z;
            o[ob + 3u] = v.w;
        }
    }

    if (TELEMETRY && tel_index != NONE) {
        if (qd == 0u) {
            for (var s = 0u; s < 5u; s++) {
                red[r * 5u + s] = select(0.0, src[s] * inv, r < nq);
            }
        }
        workgroupBarrier();
        if (t < 5u) {
            var total = 0.0;
            for (var row = 0u; row < BQ; row++) { total += red[row * 5u + t]; }
            tel[p.tel_base + step[0] * p.tel_step_stride + (tel_index * p.heads + h) * 5u + t] = total;
        }
    }
}
