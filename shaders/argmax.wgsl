// Greedy decoding's argmax over a vocabulary.
//
// argmax_rows: out[out_off + r] = the lowest index v < vocab of a largest
// x[x_off + r * x_ld + v] (ties go to the lowest id; NaN never wins; a row
// of NaN only gives 0). One workgroup of 256 threads per row: each thread
// scans its strided columns, then a tree reduction in workgroup memory keeps
// (value, index) pairs under the same order.

struct Params {
    rows: u32,
    vocab: u32,
    x_off: u32,
    x_ld: u32,
    out_off: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<u32>;

const WG: u32 = 256u;
var<workgroup> best_v: array<f32, WG>;
var<workgroup> best_i: array<u32, WG>;
var<workgroup> has: array<u32, WG>;

// Does (v, i) beat (w, j)? Larger wins, then the lower index.
fn beats(v: f32, i: u32, w: f32, j: u32) -> bool {
    return v > w || (v == w && i < j);
}

@compute @workgroup_size(256, 1, 1)
fn argmax_rows(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let r = wid.x;
    if (r >= p.rows) { return; }
    let base = p.x_off + r * p.x_ld;
    var bv = 0.0;
    var bi = 0u;
    var found = 0u;
    for (var c = t; c < p.vocab; c += WG) {
        let v = x[base + c];
        // v == v is false for NaN only.
        if (v == v && (found == 0u || beats(v, c, bv, bi))) {
            bv = v;
            bi = c;
            found = 1u;
        }
    }
    best_v[t] = bv;
    best_i[t] = bi;
    has[t] = found;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s / 2u) {
        if (t < s) {
            let o = t + s;
            if (has[o] == 1u && (has[t] == 0u || beats(best_v[o], best_i[o], best_v[t], best_i[t]))) {
                best_v[t] = best_v[o];
                best_i[t] = best_i[o];
                has[t] = 1u;
            }
        }
        workgroupBarrier();
    }
    if (t == 0u) {
        out[p.out_off + r] = best_i[0];
    }
}
