#!/usr/bin/env bash
# One-time set-up of a fresh Debian/Ubuntu machine for ewam-wgpu, idempotent:
# installs the Vulkan loader and Mesa's llvmpipe software adapter when no
# Vulkan driver is present (machines without a GPU, CI), so every kernel runs.
# Safe to run on every invocation: it does nothing when a driver is found.
set -euo pipefail

have_loader() { ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1'; }
have_icd() {
    local d
    for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d ${VK_DRIVER_FILES:+$(dirname "${VK_DRIVER_FILES%%:*}")} ${VK_ICD_FILENAMES:+$(dirname "${VK_ICD_FILENAMES%%:*}")}; do
        ls "$d"/*.json >/dev/null 2>&1 && return 0
    done
    return 1
}

if have_loader && have_icd; then
    exit 0
fi

if [ "$(uname -s)" != "Linux" ]; then
    echo "setup: no Vulkan driver found; install your GPU's Vulkan (or Metal/DX12) driver" >&2
    exit 0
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
