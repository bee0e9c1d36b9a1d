// Row gather and row scatter, one thread per output element (r, c):
//
//   gather:  y[row(y, r) + c] (=|+=) sum_t w[r, t] * table[idx[r, t], c]
//            (r < m, t < taps, c < n; w = 1 unless WEIGHTED)
//   scatter: y[row(y, idx[r]) + c] (=|+=) x[r, c]   (r < m, c < n)
//
// The table is a weight (token embeddings, position embeddings) bound as
// raw u32 words and decoded by T_DT (common/decode.wgsl). A table over the
// adapter's binding limit is split by the launcher into row ranges, one
// dispatch each: this dispatch's binding holds table rows
// row0 .. row0 + rows, and a tap whose index falls outside it (another
// dispatch's rows, or past the table's end) contributes nothing. The first
// dispatch stores (or adds, in Add mode), the later ones add (`p.add`).
// A scatter skips destinations at or past `p.rows` (y's rows); the host
// guarantees they are distinct (two threads never write one element).
//
// Rows of y go through a grouped row map (common/rows.wgsl).
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/rows.wgsl,
// common/grid.wgsl.

override WG: u32 = 64u;          // gather::WG
override T_DT: u32 = 0u;         // table storage: 0 f32, 1 f16, 2 bf16
override WEIGHTED: bool = false; // read w[r, t] (else every weight is 1)

struct Params {
    total: u32,      // m * n threads
    n: u32,          // row width
    taps: u32,       // gather: indices per output row
    row0: u32,       // gather: first table row of this dispatch's binding
    rows: u32,       // gather: table rows bound; scatter: rows of y
    table_off: u32,  // element offset of table row row0 in its binding
    idx_off: u32,
    w_off: u32,
    x_off: u32,      // scatter source
    add: u32,        // 1: y += value, 0: y = value
    _pad0: u32,
    _pad1: u32,
    y_off: u32,      // y rows: offset of row 0, ld, group, group stride
    y_ld: u32,
    y_grp: u32,
    y_gstride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> table: array<u32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read> wts: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read> x: array<f32>;

fn put(d: u32, v: f32) {
    if (p.add != 0u) {
        y[d] = y[d] + v;
    } else {
        y[d] = v;
    }
}

@compute @workgroup_size(WG, 1, 1)
fn gather(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let r = i / p.n;
    let c = i % p.n;
    var acc = 0.0;
    for (var t = 0u; t < p.taps; t++) {
        let k = p.idx_off + r * p.taps + t;
        let j = idx[k];
        // Rows of another dispatch, or past the table: nothing (never read).
        if (j < p.row0 || j - p.row0 >= p.rows) { continue; }
        let e = p.table_off + (j - p.row0) * p.n + c;
        var v = decode(table[word_of(e, T_DT)], e, T_DT);
        if (WEIGHTED) { v = v * wts[p.w_off + r * p.taps + t]; }
        acc += v;
    }
    put(map_row(r, p.y_off, p.y_ld, p.y_grp, p.y_gstride) + c, acc);
}

@compute @workgroup_size(WG, 1, 1)
fn scatter(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let r = i / p.n;
    let c = i % p.n;
    let d = idx[p.idx_off + r];
    if (d >= p.rows) { return; }
    put(map_row(d, p.y_off, p.y_ld, p.y_grp, p.y_gstride) + c, x[p.x_off + i]);
}
