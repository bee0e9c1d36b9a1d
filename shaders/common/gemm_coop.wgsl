// shaders/common/gemm_coop.wgsl: GEMM on the matrix units (cooperative
// matrices), for gemm_coop8.wgsl and gemm_coop16.wgsl, which name the
// cooperative tile types (CoopA, CoopB, CoopC) and their size T:
//   y[m, n] (op)= epilogue(x[m, :] . W[n, :] + b[n])
// with gemm_io.wgsl's parameters and epilogues; f16 operands (x converted
// from f32 when staged, W stored as f16), f32 accumulation.
//
// One workgroup is one subgroup (WG = the adapter's subgroup size, set by
// the launcher) and computes a BT x BT tile of y (BT = 2 T) as 2 x 2
// cooperative tiles. K advances BK = 2 T at a time: the x rows (through the
// row map, converted to f16) and the W rows of the tile are staged in
// workgroup memory, zero-padded past M, N and K, so any shape works. The
// accumulators go through workgroup memory once at the end, where every
// lane applies the epilogue to the elements inside M x N.
//
// Tiles: A (x) is loaded row-major (coopLoadT) from the staged [BT, BK]
// rows; B is the K x N operand W^T, which the [N, K] rows of W are in
// column-major order, so coopLoad reads it with stride BK. Offsets inside
// `&a[...]` are `let`s: naga 30's SPIR-V writer rejects inline expressions
// there.

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f16>;

override WG: u32 = 32u;
const BT: u32 = 2u * T;
const BK: u32 = 2u * T;

var<workgroup> a_t: array<f16, BT * BK>;
var<workgroup> b_t: array<f16, BT * BK>;
var<workgroup> c_t: array<f32, T * T>;

// Stage x rows m0.. and W rows n0.. for K columns k0..k0 + BK.
fn stage(m0: u32, n0: u32, k0: u32, lid: u32) {
    for (var i = lid; i < BT * BK; i += WG) {
        let r = i / BK;
        let k = k0 + i % BK;
        var a = 0.0h;
        if (m0 + r < p.m && k < p.k) {
            a = f16(x[x_row(m0 + r) + k]);
        }
        a_t[i] = a;
        var b = 0.0h;
        if (n0 + r < p.n && k < p.k) {
            b = w[p.w_off + (n0 + r) * p.k + k];
        }
        b_t[i] = b;
    }
}

// The epilogue of the T x T tile staged in c_t at (m0, n0).
fn finish(m0: u32, n0: u32, lid: u32) {
    for (var i = lid; i < T * T; i += WG) {
        let m = m0 + i / T;
        let n = n0 + i % T;
        if (m < p.m && n < p.n) {
            epilogue_store(m, n, c_t[i]);
        }
    }
}

@compute @workgroup_size(WG)
fn gemm_coop(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let m0 = wid.y * BT;
    let n0 = wid.x * BT;
    var c00: CoopC;
    var c01: CoopC;
    var c10: CoopC;
    var c11: CoopC;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        stage(m0, n0, k0, lid);
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk += T) {
            let top = kk;
            let bottom = T * BK + kk;
            let a0 = coopLoadT<CoopA>(&a_t[top], BK);
            let a1 = coopLoadT<CoopA>(&a_t[bottom], BK);
            let b0 = coopLoad<CoopB>(&b_t[top], BK);
            let b1 = coopLoad<CoopB>(&b_t[bottom], BK);
            c00 = coopMultiplyAdd(a0, b0, c00);
            c01 = coopMultiplyAdd(a0, b1, c01);
            c10 = coopMultiplyAdd(a1, b0, c10);
            c11 = coopMultiplyAdd(a1, b1, c11);
        }
        workgroupBarrier();
    }
    coopStoreT(c00, &c_t[0], T);
    workgroupBarrier();
    finish(m0, n0, lid);
    workgroupBarrier();
    coopStoreT(c01, &c_t[0], T);
    workgroupBarrier();
    finish(m0, n0 + T, lid);
    workgroupBarrier();
    coopStoreT(c10, &c_t[0], T);
    workgroupBarrier();
    finish(m0 + T, n0, lid);
    workgroupBarrier();
    coopStoreT(c11, &c_t[0], T);
    workgroupBarrier();
    finish(m0 + T, n0 + T, lid);
}
