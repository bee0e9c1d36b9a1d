#!/usr/bin/env bash
# `import ewam` on a fresh virtual environment: builds and installs the
# package with pip (maturin, PEP 517; python/ is a member of the cargo
# workspace, so it builds into this checkout's target/ and reuses what
# `cargo test --release` built there), then runs its pytest suite
# (python/tests) against `target/release/ewam` (`$CARGO_TARGET_DIR` if set;
# built first if missing).
# No torch: numpy, pytest and openpi-client (pinned as for the serve test).
#
#   tools/python-tests.sh [PYTEST ARGS...]
#
# The venv is .venv-python/ (recreated when its Python is gone); the tests
# need a GPU adapter (or llvmpipe, tools/setup.sh).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
PY="${PYTHON:-python3}"
VENV="$ROOT/.venv-python"
if ! "$VENV/bin/python" -c 'import sys' >/dev/null 2>&1; then
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/pip" install --quiet --upgrade pip
"$VENV/bin/pip" install --quiet -r tools/openpi-client-requirements.txt pytest==8.4.2
TARGET="${CARGO_TARGET_DIR:-$ROOT/target}"
[ -x "$TARGET/release/ewam" ] || cargo build --release --bin ewam
echo "python-tests: building and installing ./python (pip, maturin)"
"$VENV/bin/pip" install --quiet --force-reinstall --no-deps ./python
# From the root with the pytest script (not `python -m`, which would put the
# working directory first on sys.path): `import ewam` is the installed
# package, not python/ewam/ without its extension module.
EWAM_BIN="$TARGET/release/ewam" "$VENV/bin/pytest" -q python/tests "$@"
