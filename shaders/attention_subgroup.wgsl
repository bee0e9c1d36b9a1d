// Segmented, block-skipping flash attention for adapters with subgroups of
// at least 8 lanes, written for software adapters (llvmpipe), where a
// workgroup runs on one core with SIMD across invocations and every memory
// load is a gather: one workgroup is one 8-lane subgroup, and operands are
// shared by register broadcasts instead of workgroup memory (no barriers).
//
// Same parameters, bindings, tile lists, telemetry, hide mask and injection
// as attention.wgsl (both take the parameter block, bindings and input loaders
// from the prelude common/attention_io.wgsl). A query tile of up to 16 rows
// runs as two groups of 8 rows; keys go by chunks of 8:
//   scores  lane j owns key j of the chunk; lane l loads query row l; each
//           row's 4 dims reach every lane by subgroupShuffle;
//   softmax per row with subgroupMax / subgroupAdd over the 8 keys (online:
//           f32 running max and sum, the accumulator and the per-source
//           telemetry rescaled by exp(m_old - m_new));
//   P V     lane l owns dims 4l .. 4l+3 of every 32 (vec4 loads, D % 32 == 0);
//           each key's probability reaches every lane by subgroupShuffle.
// Loops over rows and keys are spelled out with constant indices so the
// shuffles become register broadcasts.

override D: u32 = 64u;          // head_dim, multiple of 32, <= 128
override KV_F16: bool = false;
override TELEMETRY: bool = false;

const R: u32 = 8u;              // rows per group = keys per chunk = lanes

var<private> acc: array<array<vec4<f32>, 4>, 8>;  // [row][32-dim chunk]: dims 32 c + 4 lane ..
var<private> pr: array<f32, 8>;                   // this lane's key probability per row
var<private> sc: array<f32, 8>;                   // this lane's key score per row

// Scores of the 8 rows (row i's 4 dims broadcast from lane i) against k4.
fn score4(q4: vec4<f32>, k4: vec4<f32>) {
    sc[0] += dot(subgroupBroadcast(q4, 0u), k4);
    sc[1] += dot(subgroupBroadcast(q4, 1u), k4);
    sc[2] += dot(subgroupBroadcast(q4, 2u), k4);
    sc[3] += dot(subgroupBroadcast(q4, 3u), k4);
    sc[4] += dot(subgroupBroadcast(q4, 4u), k4);
    sc[5] += dot(subgroupBroadcast(q4, 5u), k4);
    sc[6] += dot(subgroupBroadcast(q4, 6u), k4);
    sc[7] += dot(subgroupBroadcast(q4, 7u), k4);
}

// acc[i][c] += p(row i, key j) * v4 for the 8 rows; key j's probabilities
// are broadcast from lane j.
fn pv(j: u32, c: u32, v4: vec4<f32>) {
    acc[0][c] += subgroupShuffle(pr[0], j) * v4;
    acc[1][c] += subgroupShuffle(pr[1], j) * v4;
    acc[2][c] += subgroupShuffle(pr[2], j) * v4;
    acc[3][c] += subgroupShuffle(pr[3], j) * v4;
    acc[4][c] += subgroupShuffle(pr[4], j) * v4;
    acc[5][c] += subgroupShuffle(pr[5], j) * v4;
    acc[6][c] += subgroupShuffle(pr[6], j) * v4;
    acc[7][c] += subgroupShuffle(pr[7], j) * v4;
}

@compute @workgroup_size(8, 1, 1)
fn attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let qt = wid.x;
    let h = wid.y;
    if (qt >= p.n_qtiles) { return; }
    let qb = qt * QT;
    let q_input = qtiles[qb];
    let q_base = qtiles[qb + 1u];
    let q_ld = qtiles[qb + 2u];
    let nq = qtiles[qb + 3u];
    let o_base = qtiles[qb + 4u];
    let o_ld = qtiles[qb + 5u];
    let kv_begin = qtiles[qb + 6u];
    let kv_end = qtiles[qb + 7u];
    let tel_index = qtiles[qb + 8u];
    let is_action = (qtiles[qb + 9u] & 1u) != 0u;
    if (nq == 0u) { return; }
    let d4 = D / 4u;
    let dc = D / 32u; // vec4 chunks per lane in P V
    var tel_total: array<f32, 5>;
    for (var s = 0u; s < 5u; s++) { tel_total[s] = 0.0; }

    for (var g0 = 0u; g0 < nq; g0 += R) {
        let rows = min(R, nq - g0);
        // This lane's query row (clamped: lanes past `rows` load a valid row
        // and their results are dropped).
        let my_row = g0 + min(lane, rows - 1u);
        let q_row = q_base + my_row * q_ld + h * D;
        var m: array<f32, 8>;
        var l: array<f32, 8>;
        var src: array<array<f32, 5>, 8>;
        for (var i = 0u; i < R; i++) {
            m[i] = NEG;
            l[i] = 0.0;
            for (var c = 0u; c < 4u; c++) { acc[i][c] = vec4<f32>(0.0); }
            for (var s = 0u; s < 5u; s++) { src[i][s] = 0.0; }
        }

        for (var e = kv_begin; e < kv_end; e++) {
            let kt = key_tile(e, is_action);
            if (kt.hidden) { continue; }
            let k_input = kt.input;
            let k_base = kt.k_base;
            let v_base = kt.v_base;
            let k_ld = kt.ld;
            let nk = kt.rows;
            let source = kt.source;
            let f16 = kt.f16;
            for (var k0 = 0u; k0 < nk; k0 += R) {
                let valid = k0 + lane < nk;
                let my_key = min(k0 + lane, nk - 1u);
                let k_row = k_base + my_key * k_ld + h * D;
                // Scores: s[i] = q_i . k_lane for the group's rows i.
                for (var i = 0u; i < R; i++) { sc[i] = 0.0; }
                for (var d = 0u; d < d4; d++) {
                    score4(load4(q_input, q_row + 4u * d, false), load4(k_input, k_row + 4u * d, f16));
                }
                // Online softmax per row over this chunk's keys.
                for (var i = 0u; i < R; i++) {
                    let si = select(NEG, sc[i] * p.scale, valid);
                    let m_new = max(m[i], subgroupMax(si));
                    let alpha = exp(m[i] - m_new);
                    let pi = select(0.0, exp(si - m_new), valid);
                    let psum = subgroupAdd(pi);
                    l[i] = l[i] * alpha + psum;
                    m[i] = m_new;
                    pr[i] = pi;
                    for (var c = 0u; c < dc; c++) { acc[i][c] *= alpha; }
                    if (TELEMETRY) {
                        for (var s = 0u; s < 5u; s++) { src[i][s] *= alpha; }
                        if (source < 5u) { src[i][source] += psum; }
                    }
                }
                // P V: lane owns dims 32 c + 4 lane .. + 3. Keys past nk have
                // p = 0; their rows are clamped to a valid key.
                for (var c = 0u; c < dc; c++) {
                    let col = h * D + 32u * c + 4u * lane;
                    let last = nk - 1u;
                    pv(0u, c, load4(k_input, v_base + min(k0, last) * k_ld + col, f16));
                    pv(1u, c, load4(k_input, v_base + min(k0 + 1u, last) * k_ld + col, f16));
                    pv(2u, c, load4(k_input, v_base + min(k0 + 2u, last) * k_ld + col, f16));
                    pv(3u, c, load4(k_input, v_base + min(k0 + 3u, last) * k_ld + col, f16));
                    pv(4u, c, load4(k_input, v_base + min(k0 + 4u, last) * k_ld + col, f16));
                    pv(5u, c, load4(k_input, v_base + min(k0 + 5u, last) * k_ld + col, f16));
                    pv(6u, c, load4(k_input, v_base + min(k0 + 6u, last) * k_ld + col, f16));
                    pv(7u, c, load4(k_input, v_base + min(k0 + 7u, last) * k_ld + col, f16));
                }
            }
        }

        for (var i = 0u; i < rows; i++) {
            let inv = select(0.0, 1.0 / l[i], l[i] > 0.0);
            let ob = p.o_off + o_base + (g0 + i) * o_ld + h * D + 4u * lane;
            for (var c = 0u; c < dc; c++) {
                let v = acc[i][c] * inv;
                o[ob + 32u * c] = v.x;
                o[ob + 32u * c + 1u] = v.y;
                o[ob + 32u * c + 2u] = v.z;
                o[ob + 32u * c + 3u] = v.w;
            }
            if (TELEMETRY) {
                for (var s = 0u; s < 5u; s++) { tel_total[s] += src[i][s] * inv; }
            }
        }
    }

    if (TELEMETRY && tel_index != NONE && lane < 5u) {
        tel[p.tel_base + step[0] * p.tel_step_stride + (tel_index * p.heads + h) * 5u + lane] = tel_total[lane];
    }
}
