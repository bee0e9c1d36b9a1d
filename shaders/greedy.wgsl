// Greedy decoding's stop rule, one thread per sample.
//
// greedy_step, at decoding step `step` (the step-th generated position): the
// sample's state `state[state_off ..]` holds `tokens [batch, max_tokens]`
// (0xFFFFFFFF, -1 as i32, after the end), then `length [batch]`, then
// `done [batch]`. Step 0 first resets the sample's row (-1 everywhere,
// length and done 0). A sample already done is left as it is; else the
// step's id `ids[ids_off + b]` ends it when it is one of the `n_end` ids
// `ends[end_off ..]` (the end token is not written), or is written at
// `tokens[b, step]` and counted. Samples that ended keep decoding on the
// GPU (their ids are masked here), so the loop never branches on the host.

struct Params {
    batch: u32,
    max_tokens: u32,
    step: u32,
    n_end: u32,
    ids_off: u32,
    end_off: u32,
    state_off: u32,
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> ends: array<u32>;
@group(0) @binding(3) var<storage, read_write> state: array<u32>;

@compute @workgroup_size(64, 1, 1)
fn greedy_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let b = gid.x;
    if (b >= p.batch) { return; }
    let row = p.state_off + b * p.max_tokens;
    let len = p.state_off + p.batch * p.max_tokens + b;
    let done = len + p.batch;
    if (p.step == 0u) {
        for (var t = 0u; t < p.max_tokens; t = t + 1u) {
            state[row + t] = 0xFFFFFFFFu;
        }
        state[len] = 0u;
        state[done] = 0u;
    }
    if (state[done] != 0u) { return; }
    let id = ids[p.ids_off + b];
    for (var e = 0u; e < p.n_end; e = e + 1u) {
        if (ends[p.end_off + e] == id) {
            state[done] = 1u;
            return;
        }
    }
    state[row + p.step] = id;
    state[len] = state[len] + 1u;
}
