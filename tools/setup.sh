#!/usr/bin/env bash
# One-time set-up of a fresh Debian/Ubuntu machine for ewam-wgpu, idempotent
# (safe to run on every invocation: each part does nothing when already done):
# 1. installs the Vulkan loader and Mesa's llvmpipe software adapter when no
#    Vulkan driver is present (machines without a GPU, CI), so every kernel runs;
# 2. creates .venv-openpi/ with openpi's Python client (`openpi-client` from
#    PyPI, pinned in tools/openpi-client-requirements.txt) for the serve
#    end-to-end test. Without Python it warns and goes on (the test then skips),
#    except under CI=true, where every failure is fatal;
# 3. installs Debian's nginx package (only the binary is used: the fleet test,
#    tests/fleet.rs, runs its own nginx process with a config in a temporary
#    directory; the system service is not started) when `nginx` is missing.
#    Same rule: a failure warns and goes on, except under CI=true.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
in_ci() { [ "${CI:-}" = "true" ] || [ "${CI:-}" = "1" ]; }

# Not `grep -q`: it exits at the first match, ldconfig dies of SIGPIPE and,
# under pipefail, the check fails at random (and apt-get runs for nothing).
have_loader() { ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null; }
have_icd() {
    local d
    for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d ${VK_DRIVER_FILES:+$(dirname "${VK_DRIVER_FILES%%:*}")} ${VK_ICD_FILENAMES:+$(dirname "${VK_ICD_FILENAMES%%:*}")}; do
        ls "$d"/*.json >/dev/null 2>&1 && return 0
    done
    return 1
}

setup_vulkan() {
if have_loader && have_icd; then
    return 0
fi

if [ "$(uname -s)" != "Linux" ]; then
    echo "setup: no Vulkan driver found; install your GPU's Vulkan (or Metal/DX12) driver" >&2
    return 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "setup: no Vulkan driver found and no apt-get; install libvulkan1 and mesa-vulkan-drivers (llvmpipe) by hand" >&2
    exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
        echo "setup: need root (or sudo) to install mesa-vulkan-drivers" >&2
        exit 1
    fi
fi
echo "setup: no Vulkan driver found; installing libvulkan1 and mesa-vulkan-drivers (llvmpipe software adapter)" >&2
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends libvulkan1 mesa-vulkan-drivers >/dev/null
have_loader && have_icd || { echo "setup: Vulkan driver still missing after install" >&2; exit 1; }
}

setup_openpi_venv() {
    local venv="$ROOT/.venv-openpi"
    local req="$ROOT/tools/openpi-client-requirements.txt"
    local stamp="$venv/.ewam-requirements"
    if [ -x "$venv/bin/python" ] && cmp -s "$req" "$stamp" \
        && "$venv/bin/python" -c "import openpi_client.websocket_client_policy" 2>/dev/null; then
        return 0
    fi
    local py=""
    for c in python3.11 python3; do
        if command -v "$c" >/dev/null 2>&1; then py="$c"; break; fi
    done
    if [ -z "$py" ]; then
        echo "setup: no python3 found; the openpi-client end-to-end test will be skipped" >&2
        return 1
    fi
    echo "setup: creating $venv with openpi-client (PyPI) for the serve end-to-end test" >&2
    rm -rf "$venv"
    if ! "$py" -m venv "$venv" 2>/dev/null; then
        # Debian's python3 without python3-venv: fall back to virtualenv.
        rm -rf "$venv"
        "$py" -m pip install -q --disable-pip-version-check --user virtualenv >&2 || return 1
        "$py" -m virtualenv -q "$venv" >&2 || return 1
    fi
    "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req" >&2 || return 1
    "$venv/bin/python" -c "import openpi_client.websocket_client_policy" || return 1
    cp "$req" "$stamp"
}

have_nginx() { command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ]; }

# Debian's nginx for the fleet test (tests/fleet.rs): installed with its
# service kept stopped (a policy-rc.d that refuses every start, for the length
# of the install, unless the machine already has one); the test starts its own
# process on loopback ports.
setup_nginx() {
    have_nginx && return 0
    command -v apt-get >/dev/null 2>&1 || return 1
    local sudo=""
    if [ "$(id -u)" != "0" ]; then
        command -v sudo >/dev/null 2>&1 || return 1
        sudo="sudo"
    fi
    local policy=/usr/sbin/policy-rc.d made=""
    if [ ! -e "$policy" ]; then
        printf '#!/bin/sh\nexit 101\n' | $sudo tee "$policy" >/dev/null && $sudo chmod 755 "$policy" && made=1
    fi
    echo "setup: installing nginx (Debian's package) for the fleet test; its service is not started" >&2
    local rc=0
    { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends nginx >/dev/null; } || rc=1
    [ -n "$made" ] && $sudo rm -f "$policy"
    [ "$rc" = 0 ] && have_nginx
}

setup_vulkan
if ! setup_nginx; then
    if in_ci; then
        echo "setup: could not install nginx (CI=true: failing)" >&2
        exit 1
    fi
    echo "setup: could not install nginx; the fleet test (tests/fleet.rs) will be skipped" >&2
fi
if ! setup_openpi_venv; then
    if in_ci; then
        echo "setup: could not create .venv-openpi (CI=true: failing)" >&2
        exit 1
    fi
    echo "setup: could not create .venv-openpi; the openpi-client end-to-end test will be skipped" >&2
fi
