// Grouped-query flash attention with a key range per query row (Qwen3-VL:
// block-diagonal in the vision tower, causal in the LLM).
//
//   out[r, h] = sum_{j in [lo_r, hi_r)} softmax_j(scale * q[r, h] . k[j, g]) v[j, g]
//
// with g = h / group (group = heads / kv_heads query heads share a K/V
// head) and (lo_r, hi_r) = ranges[r] clamped to [0, n_keys]; an empty range
// gives zeros. q, k, v and out are f32 rows through grouped row maps; the
// parameter block's row offsets already include each operand's column
// offset, so q, k and v may be column blocks of one fused qkv buffer (bound
// three times, read-only). Element (row j, head g, dim d) of k sits at
// map_row(j, k map) + g * D + d.
//
// One workgroup computes one (query tile of BQ rows, query head): Q staged
// pre-scaled in workgroup memory, then key tiles of BK rows from the lowest
// lo to the highest hi of the tile's rows (the union of their ranges; keys
// outside it are never loaded), K and V staged in workgroup memory, an
// online softmax with f32 running max and sum per row, f32 accumulation,
// scores never materialised beyond one BQ x BK tile. 64 threads: 4 per query
// row; thread (r, qd) scores row r against keys qd, qd + 4, qd + 8, qd + 12
// and accumulates the vec4 chunks qd, qd + 4, ... of the output row (so any
// D that is a multiple of 4 up to 128 works: 8 chunks per thread at most).
// Keys outside a row's own range get probability 0 (masked explicitly, not
// through exp(-inf), so a row that has seen no key yet stays at l = 0).
//
// Prelude (kernels/shaders.rs): common/rows.wgsl.

override D: u32 = 64u;          // head_dim: a multiple of 4, <= 128

const BQ: u32 = 16u;            // query rows per tile (attention_gqa::BQ)
const BK: u32 = 16u;            // keys per tile (attention_gqa::BK)
const WG: u32 = 64u;            // 4 threads per query row (attention_gqa::WG)
const NEG: f32 = -1.0e30;
const EMPTY_LO: u32 = 0xffffffffu;

struct Params {
    m: u32,          // query rows
    n_keys: u32,
    group: u32,      // heads / kv_heads
    scale: f32,
    q_off: u32,
    q_ld: u32,
    q_grp: u32,
    q_gstride: u32,
    k_off: u32,
    k_ld: u32,
    k_grp: u32,
    k_gstride: u32,
    v_off: u32,
    v_ld: u32,
    v_grp: u32,
    v_gstride: u32,
    o_off: u32,
    o_ld: u32,
    o_grp: u32,
    o_gstride: u32,
    r_off: u32,      // element offset of ranges[0]
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read_write> o: array<f32>;
@group(0) @binding(5) var<storage, read> ranges: array<u32>;

var<workgroup> qs: array<vec4<f32>, BQ * D / 4u>;
var<workgroup> ks: array<vec4<f32>, BK * D / 4u>;
var<workgroup> vs: array<vec4<f32>, BK * D / 4u>;
var<workgroup> ps: array<f32, BQ * BK>;
var<workgroup> lo_s: array<u32, BQ>;
var<workgroup> hi_s: array<u32, BQ>;
var<workgroup> span: vec2<u32>;

fn ld4(which: u32, e: u32) -> vec4<f32> {
    switch which {
        case 0u: { return vec4(q[e], q[e + 1u], q[e + 2u], q[e + 3u]); }
        case 1u: { return vec4(k[e], k[e + 1u], k[e + 2u], k[e + 3u]); }
        default: { return vec4(v[e], v[e + 1u], v[e + 2u], v[e + 3u]); }
    }
}

// Stage this tile's row ranges (clamped; empty as [EMPTY_LO, 0)) and its
// pre-scaled Q rows; rows past the end are empty and zero.
fn stage_queries(t: u32, q0: u32, nq: u32, h: u32) {
    if (t < BQ) {
        var lo = EMPTY_LO;
        var hi = 0u;
        if (t < nq) {
            let e = p.r_off + 2u * (q0 + t);
            let h_ = min(ranges[e + 1u], p.n_keys);
            let l_ = min(ranges[e], h_);
            if (l_ < h_) {
                lo = l_;
                hi = h_;
            }
        }
        lo_s[t] = lo;
        hi_s[t] = hi;
    }
    let d4 = D / 4u;
    for (var i = t; i < BQ * d4; i += WG) {
        let row = i / d4;
        var x = vec4<f32>(0.0);
        if (row < nq) {
            let e = map_row(q0 + row, p.q_off, p.q_ld, p.q_grp, p.q_gstride) + h * D + (i % d4) * 4u;
            x = ld4(0u, e) * p.scale;
        }
        qs[i] = x;
    }
}

// Stage keys k0 .. k0 + BK of K/V head g (zero past `end`).
fn stage_keys(t: u32, k0: u32, end: u32, g: u32) {
    let d4 = D / 4u;
    for (var i = t; i < BK * d4; i += WG) {
        let key = k0 + i / d4;
        let c = g * D + (i % d4) * 4u;
        var kx = vec4<f32>(0.0);
        var vx = vec4<f32>(0.0);
        if (key < end) {
            kx = ld4(1u, map_row(key, p.k_off, p.k_ld, p.k_grp, p.k_gstride) + c);
            vx = ld4(2u, map_row(key, p.v_off, p.v_ld, p.v_grp, p.v_gstride) + c);
        }
        ks[i] = kx;
        vs[i] = vx;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn attention_gqa(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let q0 = wid.x * BQ;
    let h = wid.y;
    // Uniform across the workgroup (depends on the workgroup only).
    if (q0 >= p.m) { return; }
    let g = h / p.group;
    let nq = min(BQ, p.m - q0);
    let d4 = D / 4u;
    let r = t / 4u;   // query row of this thread
    let qd = t % 4u;  // its quarter of the tile's keys and output chunks

    stage_queries(t, q0, nq, h);
    workgroupBarrier();
    if (t == 0u) {
        var lo = EMPTY_LO;
        var hi = 0u;
        for (var i = 0u; i < BQ; i++) {
            lo = min(lo, lo_s[i]);
            hi = max(hi, hi_s[i]);
        }
        span = vec2(lo, hi);
    }
    let sp = workgroupUniformLoad(&span);
    let my_lo = lo_s[r];
    let my_hi = hi_s[r];

    var m = NEG;     // running max of row r (replicated in its 4 threads)
    var l = 0.0;     // running sum
    var acc: array<vec4<f32>, 8>;  // output chunks qd + 4 i of row r
    for (var i = 0u; i < 8u; i++) { acc[i] = vec4<f32>(0.0); }

    for (var k0 = sp.x; k0 < sp.y; k0 += BK) {
        workgroupBarrier();  // the previous tile's ks, vs and ps are read
        stage_keys(t, k0, sp.y, g);
        workgroupBarrier();

        // Scores of row r against keys qd + 4 j: one query load feeds four
        // dot products.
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
            ps[r * BK + c] = s4[j];
        }
        workgroupBarrier();

        // Every thread of row r reads the row's 16 scores and updates the
        // same statistics. Masks: key k0 + c is in row r's range.
        let rb = r * BK;
        let kb = vec4<u32>(k0) + vec4<u32>(0u, 1u, 2u, 3u);
        let ma = (kb >= vec4(my_lo)) & (kb < vec4(my_hi));
        let mb = (kb + 4u >= vec4(my_lo)) & (kb + 4u < vec4(my_hi));
        let mc = (kb + 8u >= vec4(my_lo)) & (kb + 8u < vec4(my_hi));
        let md = (kb + 12u >= vec4(my_lo)) & (kb + 12u < vec4(my_hi));
        let sa = select(vec4(NEG), vec4(ps[rb], ps[rb + 1u], ps[rb + 2u], ps[rb + 3u]), ma);
        let sb = select(vec4(NEG), vec4(ps[rb + 4u], ps[rb + 5u], ps[rb + 6u], ps[rb + 7u]), mb);
        let sc = select(vec4(NEG), vec4(ps[rb + 8u], ps[rb + 9u], ps[rb + 10u], ps[rb + 11u]), mc);
        let sd = select(vec4(NEG), vec4(ps[rb + 12u], ps[rb + 13u], ps[rb + 14u], ps[rb + 15u]), md);
        let mx = max(max(sa, sb), max(sc, sd));
        let m_new = max(m, max(max(mx.x, mx.y), max(mx.z, mx.w)));
        let alpha = exp(m - m_new);
        let pa = select(vec4(0.0), exp(sa - m_new), ma);
        let pb = select(vec4(0.0), exp(sb - m_new), mb);
        let pc = select(vec4(0.0), exp(sc - m_new), mc);
        let pd = select(vec4(0.0), exp(sd - m_new), md);
        l = l * alpha + dot(pa + pb + pc + pd, vec4(1.0));
        m = m_new;
        for (var i = 0u; i < 8u; i++) {
            let ch = qd + 4u * i;
            if (ch < d4) {
                acc[i] = acc[i] * alpha
                    + pa.x * vs[ch] + pa.y * vs[d4 + ch] + pa.z * vs[2u * d4 + ch] + pa.w * vs[3u * d4 + ch]
                    + pb.x * vs[4u * d4 + ch] + pb.y * vs[5u * d4 + ch] + pb.z * vs[6u * d4 + ch] + pb.w * vs[7u * d4 + ch]
                    + pc.x * vs[8u * d4 + ch] + pc.y * vs[9u * d4 + ch] + pc.z * vs[10u * d4 + ch] + pc.w * vs[11u * d4 + ch]
                    + pd.x * vs[12u * d4 + ch] + pd.y * vs[13u * d4 + ch] + pd.z * vs[14u * d4 + ch] + pd.w * vs[15u * d4 + ch];
            }
        }
    }

    if (r < nq) {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let ob = map_row(q0 + r, p.o_off, p.o_ld, p.o_grp, p.o_gstride) + h * D;
        for (var i = 0u; i < 8u; i++) {
            let ch = qd + 4u * i;
            if (ch < d4) {
                let x = acc[i] * inv;
                let e = ob + 4u * ch;
                o[e] = x.x;
                o[e + 1u] = x.y;
                o[e + 2u] = x.z;
                o[e + 3u] = x.w;
            }
        }
    }
}
