// Video latents <-> patch tokens, one thread per output element.
//
//   patchify:   lat [B, C, F, H, W] -> tok rows [B * T, C * pt * ph * pw]
//               tok[b * T + t][((c * pt + p) * ph + q) * pw + r]
//                   = lat[b, c, f * pt + p, i * ph + q, j * pw + r]
//   unpatchify: tok rows [B * T, pt * ph * pw * C] -> lat [B, C, F, H, W]
//               lat[b, c, f * pt + p, i * ph + q, j * pw + r]
//                   = tok[b * T + t][((p * ph + q) * pw + r) * C + c]
//
// with T = (F / pt)(H / ph)(W / pw) tokens per sample ordered (f, i, j)
// row-major. Features of patchify are (c, p, q, r) to match
// patch_embedding.weight [dim, C, pt, ph, pw]; the head's output rows are
// (p, q, r, c) with c fastest. Token rows go through a grouped row map
// (row(r) = off + ((r / grp) * gstride + r % grp) * ld), so future-frame
// tokens can land after each sample's condition tokens; latents are dense.
//
// Prelude (kernels/shaders.rs): common/rows.wgsl, common/grid.wgsl.

override WG: u32 = 64u;

struct Params {
    batch: u32,
    chans: u32,
    frames: u32,
    height: u32,
    width: u32,
    pt: u32,
    ph: u32,
    pw: u32,
    n: u32,        // output elements
    lat_off: u32,  // element offset of the latent
    tok_off: u32,  // token rows: offset of row 0, ld, group, group stride
    tok_ld: u32,
    tok_grp: u32,
    tok_gstride: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> lat_in: array<f32>;
@group(0) @binding(2) var<storage, read_write> tok_out: array<f32>;
@group(0) @binding(3) var<storage, read> tok_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> lat_out: array<f32>;

fn tok_row(r: u32) -> u32 {
    return map_row(r, p.tok_off, p.tok_ld, p.tok_grp, p.tok_gstride);
}

@compute @workgroup_size(WG, 1, 1)
fn patchify(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = invocation_index(wid, nwg, lid);
    if (e >= p.n) { return; }
    let hp = p.height / p.ph;
    let wp = p.width / p.pw;
    let tokens = (p.frames / p.pt) * hp * wp;
    let k = p.chans * p.pt * p.ph * p.pw;
    let row = e / k;
    let col = e % k;
    let b = row / tokens;
    let t = row % tokens;
    let j = t % wp;
    let i = (t / wp) % hp;
    let f = t / (wp * hp);
    let r = col % p.pw;
    let q = (col / p.pw) % p.ph;
    let pp = (col / (p.pw * p.ph)) % p.pt;
    let c = col / (p.pw * p.ph * p.pt);
    let src = p.lat_off
        + (((b * p.chans + c) * p.frames + f * p.pt + pp) * p.height + i * p.ph + q) * p.width
        + j * p.pw + r;
    tok_out[tok_row(row) + col] = lat_in[src];
}

@compute @workgroup_size(WG, 1, 1)
fn unpatchify(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = invocation_index(wid, nwg, lid);
    if (e >= p.n) { return; }
    let xx = e % p.width;
    let yy = (e / p.width) % p.height;
    let ff = (e / (p.width * p.height)) % p.frames;
    let c = (e / (p.width * p.height * p.frames)) % p.chans;
    let b = e / (p.width * p.height * p.frames * p.chans);
    let hp = p.height / p.ph;
    let wp = p.width / p.pw;
    let tokens = (p.frames / p.pt) * hp * wp;
    let t = ((ff / p.pt) * hp + yy / p.ph) * wp + xx / p.pw;
    let col = (((ff % p.pt) * p.ph + yy % p.ph) * p.pw + xx % p.pw) * p.chans + c;
    lat_out[p.lat_off + e] = tok_in[tok_row(b * tokens + t) + col];
}
