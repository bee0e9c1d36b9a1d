// shaders/common/decode.wgsl: weights bound as raw u32 words.
//
// Storage types (the launchers' `Dtype::shader_code`): 0 f32 (one element per
// word), 1 f16, 2 bf16 (two elements per word, element 2i in the low 16
// bits). f16 is decoded with unpack2x16float (no shader-f16 needed), bf16
// with bitcast<f32>(u32 << 16).

// Element i of a buffer of the given storage type, from its u32 word.
fn decode(word: u32, i: u32, dt: u32) -> f32 {
    if (dt == 0u) { return bitcast<f32>(word); }
    if (dt == 1u) { return unpack2x16float(word)[i & 1u]; }
    return bitcast<f32>(select(word << 16u, word & 0xffff0000u, (i & 1u) == 1u));
}
// Index of the word holding element i of a buffer of the given storage type.
fn word_of(i: u32, dt: u32) -> u32 { return select(i >> 1u, i, dt == 0u); }
