// Single-head attention with a wide head (head_dim = C up to CMAX, 640 in
// the Wan2.2 VAE mid block) over the pixels of NCHW frames:
//
//   out[f, c, i] = sum_j softmax_j(s_ij) v[f, c, j],
//   s_ij = scale * sum_c' q[f, c', i] k[f, c', j],   scale = 1 / sqrt(C)
//
// qkv f32 [F, 3C, N] (q channels 0..C, k C..2C, v 2C..3C of each frame),
// out f32 [F, C, N].
//
// One workgroup per (frame, query pixel i), WG threads: the scaled query
// column sits in workgroup memory; keys are taken in tiles of WG, thread t
// scoring key j0 + t (a C-long dot; neighbouring threads read neighbouring
// pixels of each k row); every thread then reads the tile's WG scores from
// workgroup memory and updates the same running max m and sum l (f32 online
// softmax, identical in all threads), and rescales and accumulates the
// output channels it owns (c = t, t + WG, ...) by sum_j p_j v[c, j].
// Workgroups in grid order (common/grid.wgsl): w = f * N + i.
//
// Prelude (kernels/shaders.rs): common/grid.wgsl.

override WG: u32 = 64u;          // attention_wide::WG
const CMAX: u32 = 1024u;         // attention_wide::MAX_CHANNELS
const NEG: f32 = -3.0e38;        // "minus infinity" of the running max

struct Params {
    total: u32,      // F * N workgroups
    c: u32,          // channels (head_dim)
    n: u32,          // pixels
    _pad0: u32,
    qkv_off: u32,
    out_off: u32,
    scale: f32,      // 1 / sqrt(C)
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

var<workgroup> qs: array<f32, CMAX>;
var<workgroup> acc: array<f32, CMAX>;
var<workgroup> ps: array<f32, WG>;

@compute @workgroup_size(WG, 1, 1)
fn attention_wide(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let w = workgroup_index(wid, nwg);
    if (w >= p.total) { return; }
    let t = lid.x;
    let n = p.n;
    let f = w / n;
    let i = w % n;
    let qb = p.qkv_off + f * 3u * p.c * n;
    let kb = qb + p.c * n;
    let vb = kb + p.c * n;
    for (var c = t; c < p.c; c += WG) {
        qs[c] = qkv[qb + c * n + i] * p.scale;
        acc[c] = 0.0;
    }
    workgroupBarrier();
    var m = NEG;
    var l = 0.0;
    for (var j0 = 0u; j0 < n; j0 += WG) {
        let j = j0 + t;
        var s = NEG;
        if (j < n) {
            s = 0.0;
            for (var c = 0u; c < p.c; c++) {
                s += qs[c] * qkv[kb + c * n + j];
            }
        }
        ps[t] = s;
        workgroupBarrier();
        let cnt = min(WG, n - j0);
        var tmax = NEG;
        for (var jj = 0u; jj < cnt; jj++) { tmax = max(tmax, ps[jj]); }
        let mn = max(m, tmax);
        let alpha = exp(m - mn);
        workgroupBarrier();
        ps[t] = select(0.0, exp(s - mn), j < n);
        workgroupBarrier();
        var tsum = 0.0;
        for (var jj = 0u; jj < cnt; jj++) { tsum += ps[jj]; }
        l = l * alpha + tsum;
        m = mn;
        for (var c = t; c < p.c; c += WG) {
            var a = 0.0;
            let row = vb + c * n + j0;
            for (var jj = 0u; jj < cnt; jj++) { a += ps[jj] * qkv[row + jj]; }
            acc[c] = acc[c] * alpha + a;
        }
        workgroupBarrier();
    }
    let inv = 1.0 / l;
    for (var c = t; c < p.c; c += WG) {
        out[p.out_off + f * p.c * n + c * n + i] = acc[c] * inv;
    }
}
