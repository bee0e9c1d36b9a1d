// Elementwise kernels, one thread per output element:
//
//   silu:      y[y_off + i] = v / (1 + exp(-v)),  v = x[x_off + i]
//   swiglu:    y[y_off + i] = silu(g) * u,  i = r * cols + c,
//              g = x[x_off + 2 r cols + c], u = x[x_off + 2 r cols + cols + c]
//   axpby:     y[y_off + i] = a * x1[x1_off + i] + b * x2[x2_off + i]
//   copy_rows: dst[row(dst, r) + c] = src[row(src, r) + c]  (r < m, c < cols)
//
// Rows of copy_rows go through grouped row maps on both sides
// (row(map, r) = off + ((r / grp) * gstride + r % grp) * ld). The copy
// source may be a weight (the action registers) bound as raw u32 words and
// decoded by SRC_DT (f32 bitcast, f16 unpack2x16float, bf16 u32 << 16).
//
// wgpu forbids binding one buffer both read-only and read-write in a
// dispatch, so an input that lives in the output's buffer (in-place
// `(q + z) / 2`, rows moved inside one stream) is read through the output
// binding instead: X_IN_Y, X2_IN_Y and SRC_IN_Y switch the reads, and the
// launcher binds the output over the union of the ranges and a dummy in the
// input's slot. Every thread reads only its own element before writing it,
// and the launcher rejects partially overlapping ranges.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/rows.wgsl,
// common/grid.wgsl.

override WG: u32 = 64u;
override X_IN_Y: bool = false;
override X2_IN_Y: bool = false;
override SRC_IN_Y: bool = false;
override SRC_DT: u32 = 0u;

struct Params {
    n: u32,        // elements (silu, axpby) or m * cols (copy_rows)
    cols: u32,     // copy_rows: row width
    a: f32,
    b: f32,
    x1_off: u32,   // silu x, axpby x1
    x2_off: u32,
    y_off: u32,
    _pad0: u32,
    src_off: u32,  // copy_rows source rows: offset of row 0, ld, group, group stride
    src_ld: u32,
    src_grp: u32,
    src_gstride: u32,
    dst_off: u32,  // copy_rows destination rows (in y)
    dst_ld: u32,
    dst_grp: u32,
    dst_gstride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x1: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<storage, read> x2: array<f32>;
@group(0) @binding(4) var<storage, read> src: array<u32>;

// SiLU(v) = v * sigmoid(v) = v / (1 + exp(-v)), of silu and swiglu.
fn silu_of(v: f32) -> f32 {
    return v / (1.0 + exp(-v));
}

fn load_x1(i: u32) -> f32 {
    if (X_IN_Y) { return y[p.x1_off + i]; }
    return x1[p.x1_off + i];
}
fn load_x2(i: u32) -> f32 {
    if (X2_IN_Y) { return y[p.x2_off + i]; }
    return x2[p.x2_off + i];
}

@compute @workgroup_size(WG, 1, 1)
fn silu(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.n) { return; }
    let v = load_x1(i);
    y[p.y_off + i] = silu_of(v);
}

@compute @workgroup_size(WG, 1, 1)
fn swiglu(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.n) { return; }
    let r = i / p.cols;
    let c = i % p.cols;
    let base = p.x1_off + 2u * r * p.cols + c;
    let g = x1[base];
    let u = x1[base + p.cols];
    y[p.y_off + i] = silu_of(g) * u;
}

@compute @workgroup_size(WG, 1, 1)
fn axpby(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.n) { return; }
    let v1 = load_x1(i);
    let v2 = load_x2(i);
    y[p.y_off + i] = p.a * v1 + p.b * v2;
}

@compute @workgroup_size(WG, 1, 1)
fn copy_rows(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.n) { return; }
    let r = i / p.cols;
    let c = i % p.cols;
    let s = map_row(r, p.src_off, p.src_ld, p.src_grp, p.src_gstride) + c;
    let d = map_row(r, p.dst_off, p.dst_ld, p.dst_grp, p.dst_gstride) + c;
    var v: f32;
    if (SRC_IN_Y) {
        v = y[s];
    } else {
        v = decode(src[word_of(s, SRC_DT)], s, SRC_DT);
    }
    y[d] = v;
}
