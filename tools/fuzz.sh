#!/usr/bin/env bash
# Fuzz the engine's parsers for a bounded time: tools/fuzz.sh [SECONDS] [TARGET...]
#
# Runs each cargo-fuzz target of fuzz/ (default: all six) for SECONDS
# (default 60) one after another on one core, and prints per target the
# executions, the working-corpus size and the findings (crash, timeout,
# out-of-memory or leak inputs written to fuzz/artifacts/TARGET/). The
# committed seeds (fuzz/corpus/TARGET) are read, never written: libFuzzer
# grows a working corpus in fuzz/work/TARGET (ignored by git), so reruns
# continue from where the last run got to. Exit status 1 if any target found
# something. Needs the nightly toolchain; installs cargo-fuzz (cargo install)
# when it is missing.
#
# EWAM_FUZZ_SANITIZER: none (default: the engine is safe Rust, and without
# ASan a target runs several times faster; overflow checks stay on) or
# address. EWAM_FUZZ_RSS_MB: libFuzzer's memory limit (default 2048).
# Targets (docs/DECISIONS.md, "Fuzzing"):
#   weights_header  safetensors header parser + weight-schema check (stfile, model/weights)
#   inputs_file     inputs file reader + Inputs::from_arrays / check (io)
#   observation     msgpack-numpy decoder + observation parser (serve/wire, serve/observation)
set -euo pipefail
cd "$(dirname "$0")/.."

seconds=${1:-60}
if ! [[ $seconds =~ ^[0-9]+$ ]] || [ "$seconds" -lt 1 ]; then
    echo "usage: tools/fuzz.sh [SECONDS] [TARGET...] (SECONDS a positive integer)" >&2
    exit 2
fi
shift || true
all=(weights_header inputs_file observation image_file front_configs tune_cache)
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=("${all[@]}")
for t in "${targets[@]}"; do
    [[ " ${all[*]} " == *" $t "* ]] || { echo "unknown target $t; expected one of: ${all[*]}" >&2; exit 2; }
done
sanitizer=${EWAM_FUZZ_SANITIZER:-none}
rss=${EWAM_FUZZ_RSS_MB:-2048}

if ! rustup toolchain list | grep -q '^nightly'; then
    echo "tools/fuzz.sh: needs the nightly toolchain (rustup toolchain install nightly)" >&2
    exit 2
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
    echo "tools/fuzz.sh: installing cargo-fuzz (cargo install cargo-fuzz)" >&2
    cargo install cargo-fuzz
fi

mkdir -p fuzz/work
if ! cargo +nightly fuzz build -s "$sanitizer" >fuzz/work/build.log 2>&1; then
    tail -30 fuzz/work/build.log >&2
    echo "tools/fuzz.sh: cargo fuzz build failed (fuzz/work/build.log)" >&2
    exit 2
fi

found=0
summary=()
for t in "${targets[@]}"; do
    mkdir -p "fuzz/work/$t" "fuzz/artifacts/$t"
    log="fuzz/work/$t.log"
    before=$(find "fuzz/artifacts/$t" -type f | wc -l)
    echo "== $t: ${seconds} s" >&2
    set +e
    cargo +nightly fuzz run -s "$sanitizer" "$t" "fuzz/work/$t" "fuzz/corpus/$t" -- \
        -max_total_time="$seconds" -timeout=20 -rss_limit_mb="$rss" -max_len=65536 \
        -print_final_stats=1 >"$log" 2>&1
    rc=$?
    set -e
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    [ -n "$execs" ] || execs=$(grep -o '^#[0-9]*' "$log" | tail -1 | tr -d '#')
    corpus=$(find "fuzz/work/$t" -type f | wc -l)
    after=$(find "fuzz/artifacts/$t" -type f | wc -l)
    new=$((after - before))
    if [ "$rc" -ne 0 ] || [ "$new" -gt 0 ]; then
        found=1
        echo "   $t: rc $rc, findings in fuzz/artifacts/$t (log $log):" >&2
        grep -E '^(==[0-9]+== ERROR|thread .* panicked|SUMMARY|artifact_prefix|Test unit written)' "$log" | head -5 >&2 || true
    fi
    summary+=("$(printf '%-15s %6s s  %12s executions  %6s corpus  %3s findings' "$t" "$seconds" "${execs:-?}" "$corpus" "$new")")
done
printf '%s\n' "${summary[@]}"
exit "$found"
