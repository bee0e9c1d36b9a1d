// Non-finite checks: read-only scans that flag NaN and +-Inf.
//
// x holds `groups` groups (samples) of `n` f32 elements each, group g from
// element x_off + g * x_gstride. An element is non-finite when its exponent
// bits are all ones (NaN or +-Inf); the test is on the bits (x is bound as
// u32 words), since WGSL lets implementations assume that float arithmetic
// never meets NaN or Inf, so `v != v` could be folded away.
//
// count_nonfinite: flags[flags_off + g] += the non-finite elements of group g.
// first_nonfinite: where group g holds any, flags[flags_off + g] =
//   min(itself, step[0] * step_mul + code): the earliest (step, code) at which
//   the group went non-finite (the host resets the slot to 0xffffffff).
//
// Grid: x = workgroups striding over a group's elements (WG threads each, a
// grid-stride loop), y = group. Each workgroup counts into workgroup memory
// and issues at most one global atomic.
//
// Prelude (kernels/shaders.rs): none.

const WG: u32 = 64u;

struct Params {
    n: u32,
    groups: u32,
    x_off: u32,
    x_gstride: u32,
    flags_off: u32,
    code: u32,
    step_mul: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<u32>;
@group(0) @binding(2) var<storage, read> step: array<u32>;
@group(0) @binding(3) var<storage, read_write> flags: array<atomic<u32>>;

var<workgroup> found: atomic<u32>;

fn non_finite(bits: u32) -> bool {
    return (bits & 0x7f800000u) == 0x7f800000u;
}

// The non-finite elements this invocation sees in group g (its strided share).
fn scan(g: u32, first: u32, stride: u32) -> u32 {
    var c = 0u;
    let base = p.x_off + g * p.x_gstride;
    for (var i = first; i < p.n; i += stride) {
        c += u32(non_finite(x[base + i]));
    }
    return c;
}

// The workgroup's total of non-finite elements of group g. The
// pipelines are built without zero-initialised workgroup memory
// (src/context.rs), so invocation 0 clears `found` first.
fn workgroup_count(g: u32, first: u32, stride: u32, lid: u32) -> u32 {
    if (lid == 0u) {
        atomicStore(&found, 0u);
    }
    workgroupBarrier();
    let c = scan(g, first, stride);
    if (c > 0u) {
        atomicAdd(&found, c);
    }
    workgroupBarrier();
    return atomicLoad(&found);
}

@compute @workgroup_size(64, 1, 1)
fn count_nonfinite(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let g = wid.y;
    let total = workgroup_count(g, wid.x * WG + lid.x, nwg.x * WG, lid.x);
    if (lid.x == 0u && total > 0u) {
        atomicAdd(&flags[p.flags_off + g], total);
    }
}

@compute @workgroup_size(64, 1, 1)
fn first_nonfinite(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let g = wid.y;
    let total = workgroup_count(g, wid.x * WG + lid.x, nwg.x * WG, lid.x);
    if (lid.x == 0u && total > 0u) {
        atomicMin(&flags[p.flags_off + g], step[0] * p.step_mul + p.code);
    }
}
