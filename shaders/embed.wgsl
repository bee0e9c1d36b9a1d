// Sinusoidal time embedding, accurate to a few 1e-7 absolute for t in [0, 1000]:
//
//   emb[r] = [cos(t_r w_0), .., cos(t_r w_{half-1}), sin(t_r w_0), .., sin(t_r w_{half-1})]
//   w_j = 10000^(-j / half)
//
// A plain f32 t * w_j is off by up to ~6e-5 rad at t = 1000 (half an ulp of
// the product), and WGSL's own sin/cos may be as loose as 2^-11 absolute.
// So the phase is formed in turns, exactly, and sin/cos are evaluated here:
//
// 1. The host splits t and f_j = w_j / (2 pi) (both computed in f64) into
//    three f32 pieces of at most 12 significant bits each, t = t0 + t1 + t2
//    and f_j = f0 + f1 + f2 (to 2^-36 relative). A product of two such pieces
//    has at most 24 significant bits, so t_a * f_b is exact in f32 on every
//    implementation (no reliance on a fused fma, which WGSL does not promise).
// 2. phase = t f_j = sum of t_a f_b for a + b <= 2 (the dropped terms are
//    below 2e-9 turns). p00 = t0 f0 is up to 160 turns; p00 - round(p00) is
//    exact; the small terms are added smallest first. The sum s has |s| <= 0.6.
// 3. s = q / 4 + u with q = round(4 s) and |u| <= 1/8 (u exact); cos and sin
//    of 2 pi u by Taylor polynomials in u (truncation < 2e-9), then rotated
//    by the quarter turns q.
//
// Prelude (kernels/shaders.rs): common/grid.wgsl.

override WG: u32 = 64u;

struct Params {
    m: u32,        // rows (timesteps)
    half: u32,     // freq_dim / 2
    t_off: u32,    // element offset of the [m, 3] time pieces
    f_off: u32,    // element offset of the [half, 3] frequency pieces
    y_off: u32,    // element offset of emb row 0 ([m, 2 * half], dense)
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> times: array<f32>;
@group(0) @binding(2) var<storage, read> freqs: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

// (2 pi)^k / k! with alternating signs, from f64.
const S1: f32 = 6.283185307179586;
const S3: f32 = -41.341702240399755;
const S5: f32 = 81.60524927607504;
const S7: f32 = -76.70585975306136;
const S9: f32 = 42.058693944897634;
const C2: f32 = -19.739208802178716;
const C4: f32 = 64.93939402266828;
const C6: f32 = -85.45681720669371;
const C8: f32 = 60.24464137187664;
const C10: f32 = -26.426256783374388;

// (cos, sin) of 2 pi s for |s| <= 0.625.
fn cos_sin_turns(s: f32) -> vec2<f32> {
    let q = round(4.0 * s);
    let u = s - 0.25 * q;
    let u2 = u * u;
    let sn = u * (S1 + u2 * (S3 + u2 * (S5 + u2 * (S7 + u2 * S9))));
    let cs = 1.0 + u2 * (C2 + u2 * (C4 + u2 * (C6 + u2 * (C8 + u2 * C10))));
    let k = (i32(q) % 4 + 4) % 4;
    if (k == 0) { return vec2<f32>(cs, sn); }
    if (k == 1) { return vec2<f32>(-sn, cs); }
    if (k == 2) { return vec2<f32>(-cs, -sn); }
    return vec2<f32>(sn, -cs);
}

@compute @workgroup_size(WG, 1, 1)
fn timestep_embedding(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.m * p.half) { return; }
    let r = i / p.half;
    let j = i % p.half;
    let t = p.t_off + 3u * r;
    let f = p.f_off + 3u * j;
    let t0 = times[t];
    let t1 = times[t + 1u];
    let t2 = times[t + 2u];
    let f0 = freqs[f];
    let f1 = freqs[f + 1u];
    let f2 = freqs[f + 2u];
    let p00 = t0 * f0;
    let small = ((t0 * f2 + t1 * f1) + t2 * f0) + (t0 * f1 + t1 * f0);
    let s = (p00 - round(p00)) + small;
    let cs = cos_sin_turns(s);
    let o = p.y_off + r * 2u * p.half + j;
    y[o] = cs.x;
    y[o + p.half] = cs.y;
}
