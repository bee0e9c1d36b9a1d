// shaders/common/grid.wgsl: flat indices over the 2-D dispatch grids that the
// launchers spread large counts over (`gpu::grid` in kernels/gpu.rs).
// A shader that includes this file declares WG, its threads per workgroup
// along x.

// Index of this workgroup, row-major over the grid.
fn workgroup_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Index of this invocation: WG per workgroup, workgroups in grid order.
fn invocation_index(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return workgroup_index(wid, nwg) * WG + lid.x;
}
