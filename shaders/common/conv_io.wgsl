// shaders/common/conv_io.wgsl: the contract of the 2-D convolution kernels
// (conv2d.wgsl, conv2d_subgroup.wgsl): overrides, parameter block,
// bindings, weight/bias decoding, the implicit im2col read and the output
// store with bias and the fused residual add.
//
//   y[f, co, oy, ox] (=|+=) b[co]
//       + sum_{ci, ky, kx} W[co, ci, t, ky, kx] * x[f, ci, oy*S + ky - PT, ox*S + kx - PL]
//
// (x taken as 0 outside [0, H) x [0, W): zero padding; padding at the
// bottom/right is implied by the output size Ho x Wo the launcher chose).
// As a GEMM: M = Cout, N = Ho*Wo (pixels), K = Cin*KH*KW with
// k = ci*KH*KW + ky*KW + kx; the im2col matrix of x is never materialised.
//
// x, y: f32, frame f at x_off + f*x_fs (y_off + f*y_fs), channel-major
// planes of H*W (Ho*Wo) pixels. W: stored f32, f16 or bf16 (W_DT, raw u32
// words, common/decode.wgsl); element (co, ci, r = ky*KW + kx) at
// w_off + co*w_cs + ci*w_is + r, which covers both a [Cout, Cin, KH, KW]
// weight (w_is = KH*KW) and one temporal tap t of a [Cout, Cin, KT, KH, KW]
// causal-conv weight (w_off += t*KH*KW, w_is = KT*KH*KW). Bias: B_DT.
// KH, KW and S are overrides, so the im2col index arithmetic divides by
// constants.

override KH: u32 = 3u;
override KW: u32 = 3u;
override S: u32 = 1u;            // stride
override W_DT: u32 = 0u;         // weight storage: 0 f32, 1 f16, 2 bf16
override B_DT: u32 = 0u;         // bias storage
override HAS_BIAS: bool = false;
override ADD: bool = false;      // y += conv(x) (fused residual)

struct Params {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    pad_top: u32,
    pad_left: u32,
    k: u32,        // Cin * KH * KW
    npix: u32,     // Ho * Wo
    x_off: u32,
    y_off: u32,
    w_off: u32,    // element of (co 0, ci 0, ky 0, kx 0) of the tap used
    w_cs: u32,     // weight elements per output channel
    w_is: u32,     // weight elements per input channel
    b_off: u32,
    x_fs: u32,     // x elements per frame (Cin * H * W)
    y_fs: u32,     // y elements per frame (Cout * Ho * Wo)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<u32>;
@group(0) @binding(3) var<storage, read> bias: array<u32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn w_at(e: u32) -> f32 { return decode(wt[word_of(e, W_DT)], e, W_DT); }
fn b_at(e: u32) -> f32 { return decode(bias[word_of(e, B_DT)], e, B_DT); }

// W[co, k], 0 past K.
fn w_elem(co: u32, k: u32) -> f32 {
    if (k >= p.k) { return 0.0; }
    let khw = KH * KW;
    return w_at(p.w_off + co * p.w_cs + (k / khw) * p.w_is + k % khw);
}

// Top-left input corner (iy0, ix0) of output pixel n (may be negative).
fn corner(n: u32) -> vec2<i32> {
    let wo = max(p.wo, 1u);
    return vec2<i32>(i32((n / wo) * S) - i32(p.pad_top), i32((n % wo) * S) - i32(p.pad_left));
}

// im2col(k, pixel with corner c) of the frame at element xb: 0 past K or
// outside the frame (zero padding).
fn x_elem(xb: u32, c: vec2<i32>, k: u32) -> f32 {
    let khw = KH * KW;
    let ci = k / khw;
    let r = k % khw;
    let iy = c.x + i32(r / KW);
    let ix = c.y + i32(r % KW);
    if (k >= p.k || iy < 0 || iy >= i32(p.h) || ix < 0 || ix >= i32(p.w)) { return 0.0; }
    return x[xb + (ci * p.h + u32(iy)) * p.w + u32(ix)];
}

// y[frame of yb, co, n] (=|+=) v + b[co], for co < Cout and n < Ho*Wo.
fn store_out(yb: u32, co: u32, n: u32, v: f32) {
    if (co >= p.cout || n >= p.npix) { return; }
    var o = v;
    if (HAS_BIAS) { o += b_at(p.b_off + co); }
    let d = yb + co * p.npix + n;
    if (ADD) { o = y[d] + o; }
    y[d] = o;
}
