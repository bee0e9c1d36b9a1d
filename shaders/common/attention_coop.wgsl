// shaders/common/attention_coop.wgsl: segmented, block-skipping flash
// attention on the matrix units (cooperative matrices), for
// attention_coop8.wgsl and attention_coop16.wgsl, which name the tile types
// (CoopA, CoopB, CoopC) and their side T (BQ and BK multiples of T).
//
// Same contract as attention.wgsl (prelude common/attention_io.wgsl: the
// tile lists, parameter block, bindings and input loaders): one workgroup
// computes one (query tile, head) over the key tiles listed for it, skipping
// hidden sources, reading injected sources from input 4, with per-source
// telemetry. One workgroup is one subgroup (WG = the adapter's fixed
// subgroup size, set by the launcher), so the cooperative operations run in
// uniform control flow.
//
//   stage   Q once (f32 -> f16, unscaled; rows past nq zero), per key tile
//           K and V (f32 or packed f16 -> f16; rows past nk zero);
//   S       = Q K^T on the matrix units: A = Q rows (row-major), B = K^T,
//           which the [BK, D] rows of K are in column-major order; f32
//           accumulators stored to s_t;
//   softmax the lanes own rows: scale, mask columns past nk, online max and
//           sum in f32 (m_t, l_t), P = exp(S - m) as f16 to p_t, the
//           correction exp(m_old - m_new) to a_t, telemetry rescaled by it;
//   P V     the f32 output tile lives in o_t: the lanes rescale it by a_t,
//           then each T x T block is loaded as an accumulator, gets P V
//           added on the matrix units and is stored back;
//   end     rows below nq written as o_t / l; telemetry summed over rows.
//
// Offsets inside `&a[...]` of cooperative loads and stores are `let`s
// (naga 30's SPIR-V writer rejects inline expressions there).

override D: u32 = 64u;          // head_dim, multiple of T, <= 128
override KV_F16: bool = false;  // K/V inputs stored as packed f16
override TELEMETRY: bool = false;
override WG: u32 = 32u;         // lanes: the adapter's subgroup size

const BQ: u32 = 16u;            // attention::BQ
const BK: u32 = 16u;            // attention::BK

var<workgroup> q_t: array<f16, BQ * D>;
var<workgroup> k_t: array<f16, BK * D>;
var<workgroup> v_t: array<f16, BK * D>;
var<workgroup> o_t: array<f32, BQ * D>;
var<workgroup> s_t: array<f32, BQ * BK>;
var<workgroup> p_t: array<f16, BQ * BK>;
var<workgroup> m_t: array<f32, BQ>;      // running max per row
var<workgroup> l_t: array<f32, BQ>;      // running sum per row
var<workgroup> a_t: array<f32, BQ>;      // this key tile's correction per row
var<workgroup> src_t: array<f32, BQ * 5u>; // per-source mass per row

// `BQ` (or `BK`) rows of `D` dims at `base + row * ld + h * D` of `input`
// into `dst` as f16; rows from `n` on are zero.
fn stage_q(input: u32, base: u32, ld: u32, n: u32, h: u32, lid: u32) {
    let d4 = D / 4u;
    for (var i = lid; i < BQ * d4; i += WG) {
        let row = i / d4;
        let c = (i % d4) * 4u;
        var v = vec4<f32>(0.0);
        if (row < n) {
            v = load4(input, base + row * ld + h * D + c, false);
        }
        let e = row * D + c;
        q_t[e] = f16(v.x);
        q_t[e + 1u] = f16(v.y);
        q_t[e + 2u] = f16(v.z);
        q_t[e + 3u] = f16(v.w);
    }
}

fn stage_kv(input: u32, k_base: u32, v_base: u32, ld: u32, n: u32, h: u32, f16in: bool, lid: u32) {
    let d4 = D / 4u;
    for (var i = lid; i < BK * d4; i += WG) {
        let row = i / d4;
        let c = (i % d4) * 4u;
        var kv = vec4<f32>(0.0);
        var vv = vec4<f32>(0.0);
        if (row < n) {
            kv = load4(input, k_base + row * ld + h * D + c, f16in);
            vv = load4(input, v_base + row * ld + h * D + c, f16in);
        }
        let e = row * D + c;
        k_t[e] = f16(kv.x);
        k_t[e + 1u] = f16(kv.y);
        k_t[e + 2u] = f16(kv.z);
        k_t[e + 3u] = f16(kv.w);
        v_t[e] = f16(vv.x);
        v_t[e + 1u] = f16(vv.y);
        v_t[e + 2u] = f16(vv.z);
        v_t[e + 3u] = f16(vv.w);
    }
}

// S = Q K^T into s_t, T x T blocks over D.
fn scores() {
    var zero: CoopC;
    for (var r0 = 0u; r0 < BQ; r0 += T) {
        for (var c0 = 0u; c0 < BK; c0 += T) {
            var acc = zero;
            for (var k0 = 0u; k0 < D; k0 += T) {
                let qa = r0 * D + k0;
                let kb = c0 * D + k0;
                let a = coopLoadT<CoopA>(&q_t[qa], D);
                let b = coopLoad<CoopB>(&k_t[kb], D);
                acc = coopMultiplyAdd(a, b, acc);
            }
            let so = r0 * BK + c0;
            coopStoreT(acc, &s_t[so], BK);
        }
    }
}

// Online softmax of the rows of s_t (keys past nk masked): P to p_t, the
// correction to a_t, running max / sum and telemetry updated.
fn softmax(nk: u32, source: u32, lid: u32) {
    for (var r = lid; r < BQ; r += WG) {
        var mt = NEG;
        for (var c = 0u; c < BK; c++) {
            if (c < nk) { mt = max(mt, s_t[r * BK + c] * p.scale); }
        }
        let m_old = m_t[r];
        let m_new = max(m_old, mt);
        let alpha = exp(m_old - m_new);
        var psum = 0.0;
        for (var c = 0u; c < BK; c++) {
            var pc = 0.0;
            if (c < nk) { pc = exp(s_t[r * BK + c] * p.scale - m_new); }
            psum += pc;
            p_t[r * BK + c] = f16(pc);
        }
        m_t[r] = m_new;
        l_t[r] = l_t[r] * alpha + psum;
        a_t[r] = alpha;
        if (TELEMETRY) {
            for (var s = 0u; s < 5u; s++) { src_t[r * 5u + s] *= alpha; }
            if (source < 5u) { src_t[r * 5u + source] += psum; }
        }
    }
}

// o_t = o_t * a_t (per row) + P V, the sum on the matrix units.
fn accumulate(lid: u32) {
    for (var i = lid; i < BQ * D; i += WG) {
        o_t[i] *= a_t[i / D];
    }
    workgroupBarrier();
    for (var r0 = 0u; r0 < BQ; r0 += T) {
        for (var d0 = 0u; d0 < D; d0 += T) {
            let oo = r0 * D + d0;
            var acc = coopLoadT<CoopC>(&o_t[oo], D);
            for (var k0 = 0u; k0 < BK; k0 += T) {
                let pa = r0 * BK + k0;
                let vb = k0 * D + d0;
                let a = coopLoadT<CoopA>(&p_t[pa], BK);
                let b = coopLoadT<CoopB>(&v_t[vb], D);
                acc = coopMultiplyAdd(a, b, acc);
            }
            coopStoreT(acc, &o_t[oo], D);
        }
    }
}

// Rows below nq of o_t / l to the output; telemetry summed over the rows.
fn finish(nq: u32, o_base: u32, o_ld: u32, h: u32, tel_index: u32, lid: u32) {
    for (var i = lid; i < BQ * D; i += WG) {
        let r = i / D;
        if (r < nq) {
            let l = l_t[r];
            let inv = select(0.0, 1.0 / l, l > 0.0);
            o[p.o_off + o_base + r * o_ld + h * D + i % D] = o_t[i] * inv;
        }
    }
    if (TELEMETRY && tel_index != NONE && lid < 5u) {
        var total = 0.0;
        for (var r = 0u; r < nq; r++) {
            let l = l_t[r];
            total += src_t[r * 5u + lid] * select(0.0, 1.0 / l, l > 0.0);
        }
        tel[p.tel_base + step[0] * p.tel_step_stride + (tel_index * p.heads + h) * 5u + lid] = total;
    }
}

@compute @workgroup_size(WG)
fn attention_coop(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let qt = wid.x;
    let h = wid.y;
    if (qt >= p.n_qtiles) { return; }
    let qb = qt * QT;
    let nq = qtiles[qb + 3u];
    let kv_begin = qtiles[qb + 6u];
    let kv_end = qtiles[qb + 7u];
    let is_action = (qtiles[qb + 9u] & 1u) != 0u;
    if (nq == 0u) { return; }

    stage_q(qtiles[qb], qtiles[qb + 1u], qtiles[qb + 2u], nq, h, lid);
    for (var i = lid; i < BQ * D; i += WG) { o_t[i] = 0.0; }
    for (var r = lid; r < BQ; r += WG) {
        m_t[r] = NEG;
        l_t[r] = 0.0;
        for (var s = 0u; s < 5u; s++) { src_t[r * 5u + s] = 0.0; }
    }

    for (var e = kv_begin; e < kv_end; e++) {
        let kt = key_tile(e, is_action);
        // Uniform across the workgroup: the same decision in every lane.
        if (kt.hidden) { continue; }
        let k_input = kt.input;
        let k_base = kt.k_base;
        let v_base = kt.v_base;
        let k_ld = kt.ld;
        let nk = kt.rows;
        let source = kt.source;
        let f16in = kt.f16;
        workgroupBarrier();
        stage_kv(k_input, k_base, v_base, k_ld, nk, h, f16in, lid);
        workgroupBarrier();
        scores();
        workgroupBarrier();
        softmax(nk, source, lid);
        workgroupBarrier();
        accumulate(lid);
    }
    workgroupBarrier();
    finish(nq, qtiles[qb + 4u], qtiles[qb + 5u], h, qtiles[qb + 8u], lid);
}
