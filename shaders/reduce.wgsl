// Row reductions.
//
// mean_rows: out[g, c] = (1 / R) * sum_{i < R} x[row(g * R + i), c] for groups
// of R consecutive logical rows (e.g. the mean over each sample's action
// tokens for the phase head). x rows go through a grouped row map like the
// GEMM's: phys(r) = (r / grp) * gstride + r % grp, element x_off + phys * ld + c.
// One invocation per output element, summing in f32 in row order.
//
// Prelude (kernels/shaders.rs): common/rows.wgsl.

struct Params {
    groups: u32,
    rows: u32,     // R
    cols: u32,
    x_off: u32,
    x_ld: u32,
    x_grp: u32,
    x_gstride: u32,
    out_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn mean_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = gid.x;
    let g = gid.y;
    if (c >= p.cols || g >= p.groups) { return; }
    var acc = 0.0;
    for (var i = 0u; i < p.rows; i++) {
        let r = g * p.rows + i;
        acc += x[map_row(r, p.x_off, p.x_ld, p.x_grp, p.x_gstride) + c];
    }
    out[p.out_off + g * p.cols + c] = acc / f32(p.rows);
}
