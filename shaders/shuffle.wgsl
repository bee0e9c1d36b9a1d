// Spatial resampling and pixel shuffles of NCHW frames (frame-major
// [F, C, H, W], f32), one thread per output element (common/grid.wgsl):
//
//   upsample2x:        y[f, c, oy, ox] = x[f, c, oy / 2, ox / 2]
//                      (nearest and "nearest-exact" agree at scale 2)
//   space_to_channel:  y[f, o, h, w] = (1 / G) sum_{g < G} v(f, o G + g, h, w)
//                      v(f, j, h, w) = x[f, c, 2h + ph, 2w + pw] if it = FT - 1, else 0
//                      j = (c FT + it) 4 + sub
//   channel_to_space:  y[fo, o, oy, ox] = x[t, j / R, oy / 2, ox / 2]
//                      t = (fo + t0) / FT, it = (fo + t0) % FT,
//                      j = (o FT + it) 4 + sub
//
// with sub = 2 ph + pw (WMAJOR false: AvgDown3D / DupUp3D) or 2 pw + ph
// (WMAJOR true: Wan's patchify / unpatchify, channel c*4 + pw*2 + ph) for
// ph = row parity, pw = column parity. space_to_channel is AvgDown3D
// (factor_s 2, factor_t FT) on single frames: the FT - 1 zero frames of its
// temporal padding give the v = 0 taps; G = 1, FT = 1 is patchify.
// channel_to_space is DupUp3D (R = repeats) on T input frames giving
// T FT - t0 output frames (t0 = FT - 1 on the first chunk, else 0); R = 1,
// FT = 1 is unpatchify.
//
// With CLAMP != 0 every output is clamped to [lo, hi] (the decoder's
// unpatchify writes its frames in [-1, 1]).
//
// Prelude (kernels/shaders.rs): common/grid.wgsl.

override WG: u32 = 64u;       // shuffle::WG

struct Params {
    total: u32,   // output elements
    cin: u32,     // x channels
    hin: u32,     // x height
    win: u32,     // x width
    cout: u32,    // y channels
    hout: u32,
    wout: u32,
    ft: u32,      // temporal factor FT
    t0: u32,      // channel_to_space: first output tap
    group: u32,   // space_to_channel: G; channel_to_space: R
    wmajor: u32,  // 1: sub = 2 pw + ph
    x_off: u32,
    y_off: u32,
    clamp: u32,   // 1: clamp outputs to [lo, hi]
    lo: f32,
    hi: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

// (frame, channel, row, column) of output element i.
fn out_index(i: u32) -> vec4<u32> {
    let col = i % p.wout;
    let r = i / p.wout;
    let row = r % p.hout;
    let r2 = r / p.hout;
    return vec4<u32>(r2 / p.cout, r2 % p.cout, row, col);
}

fn x_at(f: u32, c: u32, h: u32, w: u32) -> f32 {
    return x[p.x_off + ((f * p.cin + c) * p.hin + h) * p.win + w];
}

// Store output element i, clamped when asked. A NaN stays NaN (as
// torch.clamp and the CPU reference keep it), detected on the bits: WGSL
// lets a compiler assume floats are never NaN, so `v != v` cannot be relied on.
fn store(i: u32, v: f32) {
    let nan = (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
    y[p.y_off + i] = select(v, clamp(v, p.lo, p.hi), p.clamp != 0u && !nan);
}

fn sub_of(ph: u32, pw: u32) -> u32 {
    return select(2u * ph + pw, 2u * pw + ph, p.wmajor != 0u);
}

@compute @workgroup_size(WG, 1, 1)
fn upsample2x(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let o = out_index(i);
    store(i, x_at(o.x, o.y, o.z / 2u, o.w / 2u));
}

@compute @workgroup_size(WG, 1, 1)
fn space_to_channel(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let o = out_index(i);
    var acc = 0.0;
    for (var g = 0u; g < p.group; g++) {
        let j = o.y * p.group + g;
        let sub = j % 4u;
        let rest = j / 4u;
        if (rest % p.ft != p.ft - 1u) { continue; }
        let c = rest / p.ft;
        let ph = select(sub / 2u, sub % 2u, p.wmajor != 0u);
        let pw = select(sub % 2u, sub / 2u, p.wmajor != 0u);
        acc += x_at(o.x, c, 2u * o.z + ph, 2u * o.w + pw);
    }
    store(i, acc / f32(p.group));
}

@compute @workgroup_size(WG, 1, 1)
fn channel_to_space(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i >= p.total) { return; }
    let o = out_index(i);
    let tt = o.x + p.t0;
    let t = tt / p.ft;
    let it = tt % p.ft;
    let j = (o.y * p.ft + it) * 4u + sub_of(o.z % 2u, o.w % 2u);
    store(i, x_at(t, j / p.group, o.z / 2u, o.w / 2u));
}
