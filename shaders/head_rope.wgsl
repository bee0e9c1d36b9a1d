// Per-head q/k RMS norm and rotate-half RoPE (Qwen3 / Qwen3-VL), in place:
//
//   for every logical row r and head h, with y = x[r, h*d .. h*d + d):
//     NORM: y <- y / sqrt(mean(y^2) + eps) * w      (w [d], shared by heads)
//     ROPE: for i < d/2, (c, s) = tab[r][i]:
//           y'[i]       = y[i] c - y[i + d/2] s
//           y'[i + d/2] = y[i + d/2] c + y[i] s
//
// x: f32 rows of width heads * head_dim addressed through a grouped row map
//    (the Q or K block of a fused qkv buffer: ld may exceed the width).
// w: the norm weight bound as raw u32 words, decoded by storage type W_DT.
// tab: f32 [m, head_dim / 2, 2] of (cos, sin), one row per logical row.
//
// Thread layout: a workgroup of WG threads is WG / TPH heads of one row, TPH
// threads per head (both powers of two, TPH <= WG). Thread `lane` of a head
// owns the pairs (i, i + d/2) for i = lane, lane + TPH, ...: it sums their
// squares, the head's TPH partial sums meet in a tree over workgroup memory,
// then the same thread normalises, rotates and writes back the elements it
// read, so in place is safe without further barriers. Workgroups run over
// (row, head group) pairs in grid order; heads past `heads` in the last
// group take part in the barriers only.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/rows.wgsl,
// common/grid.wgsl.

override WG: u32 = 64u;   // threads per workgroup (head_rope::Layout)
override TPH: u32 = 32u;  // threads per head, a power of two <= WG
override W_DT: u32 = 0u;
override NORM: bool = true;
override ROPE: bool = true;

struct Params {
    m: u32,           // logical rows
    heads: u32,
    head_dim: u32,
    eps: f32,
    x_off: u32,
    x_ld: u32,
    x_grp: u32,
    x_gstride: u32,
    w_off: u32,
    tab_off: u32,     // element offset of table row 0
    head_groups: u32, // ceil(heads / (WG / TPH))
    pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<u32>;
@group(0) @binding(3) var<storage, read> tab: array<f32>;

var<workgroup> red: array<f32, WG>;

fn w_at(e: u32) -> f32 { return decode(w[word_of(e, W_DT)], e, W_DT); }

@compute @workgroup_size(WG, 1, 1)
fn head_norm_rope(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = workgroup_index(wid, nwg);
    let r = g / p.head_groups;
    // Uniform across the workgroup (depends on the workgroup only).
    if (r >= p.m) { return; }
    let li = lid.x;
    let lane = li % TPH;
    let h = (g % p.head_groups) * (WG / TPH) + li / TPH;
    let live = h < p.heads;
    let half = p.head_dim / 2u;
    let base = map_row(r, p.x_off, p.x_ld, p.x_grp, p.x_gstride) + h * p.head_dim;

    var inv = 1.0;
    if (NORM) {
        var ss = 0.0;
        if (live) {
            for (var i = lane; i < half; i += TPH) {
                let a = x[base + i];
                let b = x[base + i + half];
                ss = fma(a, a, ss);
                ss = fma(b, b, ss);
            }
        }
        red[li] = ss;
        workgroupBarrier();
        for (var s = TPH / 2u; s > 0u; s >>= 1u) {
            if (lane < s) { red[li] += red[li + s]; }
            workgroupBarrier();
        }
        inv = 1.0 / sqrt(red[li - lane] / f32(p.head_dim) + p.eps);
    }
    if (!live) { return; }

    let trow = p.tab_off + r * half * 2u;
    for (var i = lane; i < half; i += TPH) {
        var a = x[base + i];
        var b = x[base + i + half];
        if (NORM) {
            a = a * inv * w_at(p.w_off + i);
            b = b * inv * w_at(p.w_off + i + half);
        }
        if (ROPE) {
            let c = tab[trow + 2u * i];
            let s = tab[trow + 2u * i + 1u];
            let ra = a * c - b * s;
            let rb = b * c + a * s;
            a = ra;
            b = rb;
        }
        x[base + i] = a;
        x[base + i + half] = b;
    }
}
