// RMS norm over the CHANNEL axis of NCHW frames (Wan's WanRMS_norm with
// channel_first = True, `F.normalize(x, dim=1) * sqrt(C) * gamma + bias`),
// optionally followed by SiLU (the residual block's norm -> SiLU):
//
//   y[f, c, q] = act(x[f, c, q] * sqrt(C) / max(||x[f, :, q]||_2, eps) * g[c] + b[c])
//
// for frames f, channels c < C and pixels q < P; x and y f32, frame f at
// x_off + f*C*P, channel planes of P pixels; g and b weights stored f32,
// f16 or bf16 (G_DT, B_DT; common/decode.wgsl). act = SiLU v / (1 + e^-v)
// when SILU, else the identity.
//
// One thread per (frame, pixel): it sums the C squares in f32 (stride P:
// neighbouring threads read neighbouring pixels), then writes its column.
// Threads in grid order (common/grid.wgsl): i = f * P + q.
//
// Prelude (kernels/shaders.rs): common/decode.wgsl, common/grid.wgsl.

override WG: u32 = 64u;          // channel_norm::WG
override G_DT: u32 = 0u;         // gamma storage: 0 f32, 1 f16, 2 bf16
override B_DT: u32 = 0u;         // bias storage
override HAS_BIAS: bool = false;
override SILU: bool = false;

struct Params {
    total: u32,      // F * P threads
    c: u32,          // channels
    npix: u32,       // P
    _pad0: u32,
    x_off: u32,
    y_off: u32,
    g_off: u32,
    b_off: u32,
    scale: f32,      // sqrt(C)
    eps: f32,        // 1e-12
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> g: array<u32>;
@group(0) @binding(3) var<storage, read> b: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(WG, 1, 1)
fn channel_norm(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let f = i / p.npix;
    let q = i % p.npix;
    let base = f * p.c * p.npix + q;
    var ss = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let v = x[p.x_off + base + c * p.npix];
        ss += v * v;
    }
    let inv = p.scale / max(sqrt(ss), p.eps);
    for (var c = 0u; c < p.c; c++) {
        let e = base + c * p.npix;
        let ge = p.g_off + c;
        var v = x[p.x_off + e] * inv * decode(g[word_of(ge, G_DT)], ge, G_DT);
        if (HAS_BIAS) {
            let be = p.b_off + c;
            v += decode(b[word_of(be, B_DT)], be, B_DT);
        }
        if (SILU) { v = v / (1.0 + exp(-v)); }
        y[p.y_off + e] = v;
    }
}
