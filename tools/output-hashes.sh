#!/usr/bin/env bash
# SHA-256 of the engine's outputs on every fixture and on the demo's model and
# observation, for checking that a refactor keeps the f32 path bit-identical:
# run it before and after and diff the two lists.
#
#   tools/output-hashes.sh [EWAM_BINARY] > hashes.txt
#
# Cases: the five fixtures with the flags of tests/fixtures/README.md (plus an
# intervention and recompute-free capture/inject where the fixture allows), the
# demo (random `small` weights, seed 0, one synthetic observation at 192 VL
# tokens, 5 steps, telemetry), and a bf16 `small` model at batch 3. Output
# files are safetensors written by `ewam infer`/`ewam probe`; their bytes are
# hashed whole (header included, which holds only shapes and dtypes), but the
# outputs of `ewam infer`, whose arrays are hashed without
# `attention.allocation_queries` (added with the bidirectional mask; its own
# check is the fixtures), so lists from before and after it compare.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
EWAM="${1:-$ROOT/target/release/ewam}"
FIX="$ROOT/tests/fixtures"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

hash() { sha256sum "$1" | cut -d' ' -f1; }
# The arrays of a safetensors file but those named after it (name, dtype,
# shape and bytes of each, in name order), hashed: an outputs file's older
# arrays compare across versions that added new ones.
arrays_hash() {
    python3 - "$@" <<'PY'
import hashlib, json, struct, sys
path, skip = sys.argv[1], set(sys.argv[2:])
raw = open(path, "rb").read()
n = struct.unpack("<Q", raw[:8])[0]
header, data = json.loads(raw[8:8 + n]), raw[8 + n:]
h = hashlib.sha256()
for name in sorted(k for k in header if k != "__metadata__" and k not in skip):
    t = header[name]
    a, b = t["data_offsets"]
    h.update(json.dumps([name, t["dtype"], t["shape"]]).encode() + data[a:b])
print(h.hexdigest())
PY
}
infer() { # name, model, inputs, extra flags...
    local name=$1 model=$2 inputs=$3
    shift 3
    "$EWAM" infer --weights "$model" --inputs "$inputs" --out "$WORK/$name.safetensors" \
        --steps 5 --attention-allocation "$@" >/dev/null 2>&1
    echo "$(arrays_hash "$WORK/$name.safetensors" attention.allocation_queries)  $name"
}

for f in tiny-isolated tiny-full tiny-cross; do
    infer "$f" "$FIX/$f/model.safetensors" "$FIX/$f/inputs.safetensors"
done
infer tiny-rtc-inpaint "$FIX/tiny-rtc-inpaint/model.safetensors" "$FIX/tiny-rtc-inpaint/inputs.safetensors" \
    --rtc inpaint --rtc-horizon 5
infer tiny-rtc-guided "$FIX/tiny-rtc-guided/model.safetensors" "$FIX/tiny-rtc-guided/inputs.safetensors" \
    --rtc guided --rtc-horizon 5 --rtc-beta 5
infer tiny-isolated-intervene "$FIX/tiny-isolated/model.safetensors" "$FIX/tiny-isolated/inputs.safetensors" \
    --intervene future@0-1
infer tiny-full-intervene "$FIX/tiny-full/model.safetensors" "$FIX/tiny-full/inputs.safetensors" \
    --intervene vl@1-1 --intervene action@0-0

# Capture one fixture's future K/V, inject it into another observation.
M="$FIX/tiny-isolated/model.safetensors"
"$EWAM" init-inputs --weights "$M" --batch 2 --vl-tokens 9 --seed 3 --out "$WORK/other.safetensors" >/dev/null 2>&1
"$EWAM" probe --weights "$M" --inputs "$FIX/tiny-isolated/inputs.safetensors" --capture future@0-1 \
    --out "$WORK/cap" >/dev/null 2>&1
echo "$(hash "$WORK/cap/kv-future-0-1.safetensors")  capture-future"
"$EWAM" probe --weights "$M" --inputs "$FIX/tiny-isolated/inputs.safetensors" --capture vl@0-1 \
    --out "$WORK/capvl" >/dev/null 2>&1
echo "$(hash "$WORK/capvl/kv-vl-0-1.safetensors")  capture-vl"
"$EWAM" probe --weights "$M" --inputs "$WORK/other.safetensors" --inject "$WORK/cap/kv-future-0-1.safetensors" \
    --out "$WORK/inj" >/dev/null 2>&1
echo "$(hash "$WORK/inj/allocation.csv")  inject-future-allocation"

# The demo's model and observation.
"$EWAM" init-weights --preset small --seed 0 --out "$WORK/small.safetensors" >/dev/null 2>&1
"$EWAM" init-inputs --weights "$WORK/small.safetensors" --batch 1 --vl-tokens 192 --seed 0 \
    --out "$WORK/demo-inputs.safetensors" >/dev/null 2>&1
infer demo "$WORK/small.safetensors" "$WORK/demo-inputs.safetensors"

# bf16 weights, batch 3.
"$EWAM" init-weights --preset small --seed 1 --dtype bf16 --out "$WORK/small-bf16.safetensors" >/dev/null 2>&1
"$EWAM" init-inputs --weights "$WORK/small-bf16.safetensors" --batch 3 --vl-tokens 40 --seed 2 \
    --out "$WORK/b3.safetensors" >/dev/null 2>&1
infer small-bf16-batch3 "$WORK/small-bf16.safetensors" "$WORK/b3.safetensors"
