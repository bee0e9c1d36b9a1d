// One Euler step of both flows, in one dispatch (thread per element):
//
//   video  (i <  n_v):  x_v[i] += (sigma_v_next - sigma_v) * v_v[i]
//   action (k <  n_a):  x_a[k] += (sigma_a_next - sigma_a) * v_a[k]
//
// x_a, v_a are [B, chunk, action_dim]; x_v, v_v flat in latent layout. The
// four sigmas come from a small f32 storage buffer (sigma_v, sigma_v_next,
// sigma_a, sigma_a_next), so the same dispatch replays every step after the
// executor writes the step's sigmas.
//
// Real-time chunking of the action chunk (MODE; SPEC section 7), with the
// prefix Y [B, chunk, action_dim]:
//   1 inpaint: after the update, rows i < delay[b] of each sample's chunk are
//              set to Y (so every step starts from x[:d] = Y[:d] and the
//              output ends there);
//   2 guided:  before the update, x0_hat = x - sigma_a v, e = W[b, i] (Y - x0_hat),
//              v <- v - w(sigma_a) e with w = min(beta, ((1-s)^2 + s^2) / ((1-s) s)),
//              w = beta at s = 1 (and at s = 0, the limit), W the host's soft mask [B, chunk].
//
// Prelude (kernels/shaders.rs): common/grid.wgsl.

override WG: u32 = 64u;
override MODE: u32 = 0u; // 0 plain, 1 inpaint, 2 guided

struct Params {
    n_v: u32,
    n_a: u32,
    chunk: u32,
    action_dim: u32,
    xv_off: u32,
    vv_off: u32,
    xa_off: u32,
    va_off: u32,
    sig_off: u32,
    delay_off: u32,
    y_off: u32,
    w_off: u32,
    beta: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> xv: array<f32>;
@group(0) @binding(2) var<storage, read> vv: array<f32>;
@group(0) @binding(3) var<storage, read_write> xa: array<f32>;
@group(0) @binding(4) var<storage, read> va: array<f32>;
@group(0) @binding(5) var<storage, read> sig: array<f32>;
@group(0) @binding(6) var<storage, read> delay: array<u32>;
@group(0) @binding(7) var<storage, read> prefix: array<f32>;
@group(0) @binding(8) var<storage, read> wmask: array<f32>;

fn guidance_weight(s: f32) -> f32 {
    if (s >= 1.0 || s <= 0.0) { return p.beta; }
    let q = 1.0 - s;
    return min(p.beta, (q * q + s * s) / (q * s));
}

@compute @workgroup_size(WG, 1, 1)
fn flow_step(
    @builtin(local_invocation_id) lid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_index(wid, nwg, lid);
    if (i < p.n_v) {
        let dt = sig[p.sig_off + 1u] - sig[p.sig_off];
        let e = p.xv_off + i;
        xv[e] = fma(dt, vv[p.vv_off + i], xv[e]);
        return;
    }
    let k = i - p.n_v;
    if (k >= p.n_a) { return; }
    let sa = sig[p.sig_off + 2u];
    let dt = sig[p.sig_off + 3u] - sa;
    let e = p.xa_off + k;
    let x = xa[e];
    var v = va[p.va_off + k];
    let row = k / p.action_dim; // b * chunk + i
    if (MODE == 2u) {
        let x0 = x - sa * v;
        let err = wmask[p.w_off + row] * (prefix[p.y_off + k] - x0);
        v = v - guidance_weight(sa) * err;
    }
    var out = fma(dt, v, x);
    if (MODE == 1u) {
        if (row % p.chunk < delay[p.delay_off + row / p.chunk]) {
            out = prefix[p.y_off + k];
        }
    }
    xa[e] = out;
}
