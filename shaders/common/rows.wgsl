// shaders/common/rows.wgsl: grouped row maps (`RowMap` in kernels/tensor.rs).
//
// A map is four parameter words: the element offset of row 0, the elements
// between consecutive rows (ld), the rows per group (grp) and the physical
// rows between groups (gstride). Logical row r sits at physical row
// (r / grp) * gstride + r % grp.

// Element offset of logical row r.
fn map_row(r: u32, off: u32, ld: u32, grp: u32, gstride: u32) -> u32 {
    return off + ((r / grp) * gstride + r % grp) * ld;
}
