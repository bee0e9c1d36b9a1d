// Row norms over the last dimension, one workgroup per logical row.
//
//   layernorm_mod:    y[r] = LN(x[r]) * (1 + scale[r]) + shift[r]
//                     scale[r][c] = mw[w_off + c] + tab[tab_scale + slot[r] * tab_ld + c]
//                     shift[r][c] = mw[b_off + c] + tab[tab_shift + slot[r] * tab_ld + c]
//   layernorm_affine: y[r] = LN(x[r]) * w + b
//   rmsnorm:          y[r] = x[r] / sqrt(mean(x[r]^2) + eps) * w
//
// LN has no affine; biased variance, eps inside the square root. x and y are
// f32 rows addressed through grouped row maps (row r at
// off + ((r / grp) * gstride + r % grp) * ld). mw, w and b are weights bound
// as raw u32 words and decoded per element by storage type (W_DT, B_DT):
// f32 bitcast, f16 unpack2x16float, bf16 bitcast<f32>(u32 << 16).
//
// Statistics are f32. Each thread runs Welford's update over its strided
// share of the row (one load per element), then the workgroup combines the
// (count, mean, M2) triples pairwise (Chan et al.), so the variance never
// suffers the cancellation of sum(x^2) - n mean^2. The output pass loads x a
// second time: two loads per element in all.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/rows.wgsl,
// common/grid.wgsl.

override WG: u32 = 128u; // threads per row; a power of two
override W_DT: u32 = 0u; // storage type of mw / w: 0 f32, 1 f16, 2 bf16
override B_DT: u32 = 0u; // storage type of b

struct Params {
    m: u32,          // logical rows
    n: u32,          // row width
    eps: f32,
    _pad0: u32,
    x_off: u32,      // element offset of x row 0
    x_ld: u32,
    x_grp: u32,
    x_gstride: u32,
    y_off: u32,
    y_ld: u32,
    y_grp: u32,
    y_gstride: u32,
    w_off: u32,      // element offset of w (layernorm_mod: of mw's scale chunk)
    b_off: u32,      // element offset of b (layernorm_mod: of mw's shift chunk)
    tab_scale: u32,  // element offset of the scale part of table row 0
    tab_shift: u32,  // element offset of the shift part of table row 0
    tab_ld: u32,     // elements per table row
    slot_off: u32,   // element offset of slot[0]
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> w: array<u32>;
@group(0) @binding(4) var<storage, read> b: array<u32>;
@group(0) @binding(5) var<storage, read> tab: array<f32>;
@group(0) @binding(6) var<storage, read> slot: array<u32>;

var<workgroup> s_cnt: array<f32, WG>;
var<workgroup> s_mean: array<f32, WG>;
var<workgroup> s_m2: array<f32, WG>;

fn w_at(e: u32) -> f32 { return decode(w[word_of(e, W_DT)], e, W_DT); }
fn b_at(e: u32) -> f32 { return decode(b[word_of(e, B_DT)], e, B_DT); }

fn x_row(r: u32) -> u32 {
    return map_row(r, p.x_off, p.x_ld, p.x_grp, p.x_gstride);
}
fn y_row(r: u32) -> u32 {
    return map_row(r, p.y_off, p.y_ld, p.y_grp, p.y_gstride);
}

// (mean, 1 / sqrt(var + eps)) of the row starting at element xr.
fn ln_stats(li: u32, xr: u32) -> vec2<f32> {
    var cnt = 0.0;
    var mean = 0.0;
    var m2 = 0.0;
    for (var c = li; c < p.n; c += WG) {
        let v = x[xr + c];
        cnt += 1.0;
        let d = v - mean;
        mean += d / cnt;
        m2 = fma(d, v - mean, m2);
    }
    s_cnt[li] = cnt;
    s_mean[li] = mean;
    s_m2[li] = m2;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) {
            let na = s_cnt[li];
            let nb = s_cnt[li + s];
            if (nb > 0.0) {
                let nt = na + nb;
                let d = s_mean[li + s] - s_mean[li];
                let f = nb / nt;
                s_mean[li] = fma(d, f, s_mean[li]);
                s_m2[li] = s_m2[li] + s_m2[li + s] + d * d * na * f;
                s_cnt[li] = nt;
            }
        }
        workgroupBarrier();
    }
    let var_ = s_m2[0] / f32(p.n);
    return vec2<f32>(s_mean[0], 1.0 / sqrt(var_ + p.eps));
}

@compute @workgroup_size(WG, 1, 1)
fn layernorm_mod(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_index(wid, nwg);
    if (r >= p.m) { return; }
    let li = lid.x;
    let xr = x_row(r);
    let yr = y_row(r);
    let st = ln_stats(li, xr);
    let tr = slot[p.slot_off + r] * p.tab_ld;
    for (var c = li; c < p.n; c += WG) {
        let scale = w_at(p.w_off + c) + tab[p.tab_scale + tr + c];
        let shift = w_at(p.b_off + c) + tab[p.tab_shift + tr + c];
        y[yr + c] = fma((x[xr + c] - st.x) * st.y, 1.0 + scale, shift);
    }
}

@compute @workgroup_size(WG, 1, 1)
fn layernorm_affine(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_index(wid, nwg);
    if (r >= p.m) { return; }
    let li = lid.x;
    let xr = x_row(r);
    let yr = y_row(r);
    let st = ln_stats(li, xr);
    for (var c = li; c < p.n; c += WG) {
        y[yr + c] = fma((x[xr + c] - st.x) * st.y, w_at(p.w_off + c), b_at(p.b_off + c));
    }
}

@compute @workgroup_size(WG, 1, 1)
fn rmsnorm(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_index(wid, nwg);
    if (r >= p.m) { return; }
    let li = lid.x;
    let xr = x_row(r);
    let yr = y_row(r);
    var ss = 0.0;
    for (var c = li; c < p.n; c += WG) {
        let v = x[xr + c];
        ss = fma(v, v, ss);
    }
    s_m2[li] = ss;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (li < s) { s_m2[li] += s_m2[li + s]; }
        workgroupBarrier();
    }
    let inv = 1.0 / sqrt(s_m2[0] / f32(p.n) + p.eps);
    for (var c = li; c < p.n; c += WG) {
        y[yr + c] = x[xr + c] * inv * w_at(p.w_off + c);
    }
}
