// shaders/common/attention_io.wgsl: the contract both attention kernels
// (attention.wgsl, attention_subgroup.wgsl) share: the tile-list layout, the
// parameter block (`attention::Params` in kernels/attention/launch.rs),
// bindings 0..10 and the input loaders. Each kernel declares its own
// overrides (D, KV_F16, TELEMETRY).

const QT: u32 = 10u;            // u32 fields per query tile (attention::QT)
const KT: u32 = 8u;             // u32 fields per key tile (attention::KT)
const NONE: u32 = 0xffffffffu;
const NEG: f32 = -1.0e30;

struct Params {
    heads: u32,
    n_qtiles: u32,
    scale: f32,
    hide_mask: u32,
    inject_mask: u32,        // bit per source read from input 4; 0 = none
    inject_base: u32,        // element base of the injected K/V in input 4
    inject_step_stride: u32, // elements between steps of the injected K/V
    inject_ld: u32,          // elements per injected row (K then V: 2 * heads * D)
    tel_base: u32,
    tel_step_stride: u32,
    input_off0: u32,
    input_off1: u32,
    input_off2: u32,
    input_off3: u32,
    input_off4: u32,
    o_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> s0: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read> s1: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> s2: array<vec4<u32>>;
@group(0) @binding(4) var<storage, read> s3: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read> s4: array<vec4<u32>>;
@group(0) @binding(6) var<storage, read_write> o: array<f32>;
@group(0) @binding(7) var<storage, read> qtiles: array<u32>;
@group(0) @binding(8) var<storage, read> ktiles: array<u32>;
@group(0) @binding(9) var<storage, read_write> tel: array<f32>;
@group(0) @binding(10) var<storage, read> step: array<u32>;

fn input_off(input: u32) -> u32 {
    switch input {
        case 0u: { return p.input_off0; }
        case 1u: { return p.input_off1; }
        case 2u: { return p.input_off2; }
        case 3u: { return p.input_off3; }
        default: { return p.input_off4; }
    }
}

fn raw(input: u32, i: u32) -> vec4<u32> {
    switch input {
        case 0u: { return s0[i]; }
        case 1u: { return s1[i]; }
        case 2u: { return s2[i]; }
        case 3u: { return s3[i]; }
        default: { return s4[i]; }
    }
}

// Elements e .. e+3 of a input (e a multiple of 4), as f32.
fn load4(input: u32, e: u32, f16: bool) -> vec4<f32> {
    let ea = e + input_off(input);
    if (!f16) {
        return bitcast<vec4<f32>>(raw(input, ea / 4u));
    }
    let w = raw(input, ea / 8u);
    if ((ea & 4u) == 0u) {
        return vec4(unpack2x16float(w.x), unpack2x16float(w.y));
    }
    return vec4(unpack2x16float(w.z), unpack2x16float(w.w));
}

// Key tile e of the list as the kernels read it: the binding and placement
// of its K and V rows, their count and source, with the action queries'
// hide mask (`hidden`) and K/V injection (input 4, f32) applied. Reads only
// uniform data, so a caller's decision on it is uniform across the workgroup.
struct KeyTile {
    input: u32,
    k_base: u32,
    v_base: u32,
    ld: u32,
    rows: u32,
    source: u32,
    hidden: bool,
    f16: bool,
}

fn key_tile(e: u32, is_action: bool) -> KeyTile {
    let kb = e * KT;
    let source = ktiles[kb + 5u];
    let inj_row = ktiles[kb + 6u];
    var t = KeyTile(ktiles[kb], ktiles[kb + 1u], ktiles[kb + 2u], ktiles[kb + 3u], ktiles[kb + 4u], source, false, KV_F16);
    t.hidden = is_action && source < 5u && ((p.hide_mask >> source) & 1u) != 0u;
    if (is_action && source < 5u && ((p.inject_mask >> source) & 1u) != 0u) {
        t.input = 4u;
        t.ld = p.inject_ld;
        t.k_base = p.inject_base + step[0] * p.inject_step_stride + inj_row * t.ld;
        t.v_base = t.k_base + p.heads * D;
        t.f16 = false;
    }
    return t;
}
