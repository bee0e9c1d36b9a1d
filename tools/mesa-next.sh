#!/usr/bin/env bash
# Mesa 26's lavapipe (Debian trixie-backports' mesa-vulkan-drivers), for the
# cooperative-matrix work, on a Debian bookworm machine without installing
# anything system-wide. Bookworm's Mesa 22 llvmpipe has no
# VK_KHR_cooperative_matrix; Mesa 26's lavapipe has 8x8x8 f16 -> f16/f32.
#
# Resolves mesa-vulkan-drivers (trixie-backports) and libvulkan1 (trixie) with
# their whole dependency closure (glibc, libstdc++, LLVM 19, ...) against an
# empty dpkg status, downloads them with `apt-get download` (own sources list,
# state and cache, so the system's apt is untouched), extracts them with
# `dpkg -x`, and writes an ICD json pointing at the extracted
# libvulkan_lvp.so. `tools/mesa-next-run PROGRAM ARGS...` then runs a program
# with trixie's dynamic loader, libraries and lavapipe.
#
# Idempotent: does nothing (no network) when the cache is complete. Cache:
# ${EWAM_CACHE:-~/.cache/ewam}/mesa-next; `--force` rebuilds it. The Debian
# mirror is the one the system's apt sources use (deb.debian.org otherwise);
# EWAM_DEBIAN_MIRROR overrides it.
set -euo pipefail
ROOT_DIR="$(cd "$(dirname "$0")/.." && pwd)"
HOME="${HOME:-$(cd ~ && pwd)}"
CACHE_BASE="${EWAM_CACHE:-$HOME/.cache/ewam}"
mkdir -p "$CACHE_BASE"
CACHE="$(cd "$CACHE_BASE" && pwd)/mesa-next"
SYSROOT="$CACHE/root"
LIBDIR="$SYSROOT/usr/lib/x86_64-linux-gnu"
LDSO="$LIBDIR/ld-linux-x86-64.so.2"
STAMP="$CACHE/complete"
ICD="$CACHE/lvp_icd.json"
# Present when the system keyring can verify trixie (EWAM_TRIXIE_KEY: tests).
TRIXIE_KEY="${EWAM_TRIXIE_KEY:-/usr/share/keyrings/debian-archive-trixie-automatic.gpg}"
# What is resolved: the package/suite pairs (apt's `pkg/suite` syntax).
ROOTS=(mesa-vulkan-drivers/trixie-backports libvulkan1/trixie)

say() { echo "mesa-next: $*" >&2; }
die() {
    say "error: $*"
    exit 1
}

complete() {
    [ -f "$STAMP" ] && [ -x "$LDSO" ] && [ -f "$LIBDIR/libvulkan_lvp.so" ] \
        && [ -f "$LIBDIR/libvulkan.so.1" ] && [ -f "$ICD" ]
}

# The Debian mirror of the system's apt sources (deb822 or one-line form).
mirror() {
    if [ -n "${EWAM_DEBIAN_MIRROR:-}" ]; then
        echo "$EWAM_DEBIAN_MIRROR"
        return
    fi
    local m
    m="$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources 2>/dev/null \
        | grep -v '^[[:space:]]*#' | grep -oE '(https?|file)://[^][[:space:]]+/debian/?([[:space:]]|$)' \
        | head -n1 | tr -d '[:space:]')" || true
    echo "${m:-http://deb.debian.org/debian}"
}

# The apt options of a cache-local apt tree DIR (sources, state, cache).
apt_opts() {
    APT_OPTS=(
        -o "Dir::Etc::SourceList=$1/etc/sources.list"
        -o "Dir::Etc::SourceParts=$1/etc/sources.list.d"
        -o "Dir::Etc::Preferences=$1/etc/preferences"
        -o "Dir::Etc::PreferencesParts=$1/etc/preferences.d"
        -o "Dir::State=$1/state"
        -o "Dir::State::status=$1/state/status"
        -o "Dir::Cache=$1/cache"
        -o "Dir::Cache::archives=$1/cache/archives"
        -o "APT::Architecture=amd64"
        -o "Acquire::IndexTargets::deb::DEP-11::DefaultEnabled=false"
        -o "Acquire::Languages=none"
        -o "APT::Install-Recommends=false"
    )
}

# A fresh cache-local apt tree under DIR (empty dpkg status and preferences).
apt_tree() {
    [ -n "$1" ] || die "apt_tree without a directory"
    mkdir -p "$1/etc/sources.list.d" "$1/etc/preferences.d" "$1/state/lists/partial" \
        "$1/cache/archives/partial"
    : >"$1/state/status"
    : >"$1/etc/preferences"
}

# An older bookworm keyring without trixie's keys: fetch bookworm's current
# debian-archive-keyring (verified with the keys the system has) into the
# cache and print its keyring's path. Nothing is installed.
bootstrap_keyring() {
    local m="$1" key="$2" apt="$CACHE/apt-keyring" dir="$CACHE/keyring"
    say "the system keyring has no trixie keys; fetching bookworm's current debian-archive-keyring"
    apt_tree "$apt"
    printf 'deb [signed-by=%s] %s %s main\n' "$key" "$m" bookworm "$key" "$m" bookworm-updates \
        >"$apt/etc/sources.list"
    apt_opts "$apt"
    apt-get "${APT_OPTS[@]}" -q update >"$CACHE/keyring.log" 2>&1 \
        && rm -rf "$dir" && mkdir -p "$dir/debs" \
        && (cd "$dir/debs" && apt-get "${APT_OPTS[@]}" download debian-archive-keyring) >>"$CACHE/keyring.log" 2>&1 \
        && dpkg -x "$(ls "$dir"/debs/debian-archive-keyring_*.deb | head -n1)" "$dir" \
        || die "could not fetch debian-archive-keyring from bookworm; see $CACHE/keyring.log"
    [ -f "$dir/usr/share/keyrings/debian-archive-trixie-automatic.gpg" ] \
        || die "bookworm's debian-archive-keyring has no trixie keys either (upgrade debian-archive-keyring)"
    echo "$dir/usr/share/keyrings/debian-archive-keyring.gpg"
}

APT_OPTS=()
apt_setup() {
    local apt="$CACHE/apt" m
    m="$(mirror)"
    m="${m%/}"
    apt_tree "$apt"
    local key=/usr/share/keyrings/debian-archive-keyring.gpg
    [ -f "$key" ] || die "$key missing (install debian-archive-keyring)"
    # Bookworm's keyring has trixie's keys from 2023.3+deb12u2 (12.11) on.
    if [ ! -f "$TRIXIE_KEY" ]; then
        key="$(bootstrap_keyring "$m" "$key")"
    fi
    cat >"$apt/etc/sources.list" <<EOF
deb [signed-by=$key] $m trixie main
deb [signed-by=$key] $m trixie-backports main
EOF
    # The system's apt.conf.d stays in force (proxies); everything that
    # names a place is ours, and the empty status makes apt resolve the
    # whole closure.
    apt_opts "$apt"
    say "mirror $m (trixie, trixie-backports)"
}

# Package=version lines of the closure of ROOTS.
resolve() {
    apt-get "${APT_OPTS[@]}" -s install "${ROOTS[@]}" 2>"$CACHE/resolve.err" \
        | sed -n 's/^Inst \([^ ]*\) (\([^ ]*\) .*/\1=\2/p'
}

# The downloaded .deb of PKG=VERSION, or nothing. apt-get download names it
# pkg_version_arch.deb with the epoch's colon as %3a.
deb_of() {
    local name="${1%%=*}" ver="${1#*=}"
    ls "$CACHE/debs/${name}_${ver//:/%3a}_"*.deb 2>/dev/null | head -n1 || true
}

build() {
    command -v apt-get >/dev/null && command -v dpkg >/dev/null \
        || die "needs apt-get and dpkg (Debian/Ubuntu)"
    [ "$(dpkg --print-architecture)" = amd64 ] || die "only amd64 is supported"
    local t0=$SECONDS
    rm -rf "$STAMP" "$SYSROOT" "$CACHE/debs.new"
    apt_setup
    say "apt-get update (trixie lists into $CACHE/apt)"
    apt-get "${APT_OPTS[@]}" -q update >"$CACHE/update.log" 2>&1 \
        || die "apt-get update of trixie failed; see $CACHE/update.log: $(grep -E '^(E|W):' "$CACHE/update.log" | head -n3 | tr '\n' ' ')"
    local pkgs
    pkgs="$(resolve)" || true
    [ -n "$pkgs" ] && grep -q '^mesa-vulkan-drivers=' <<<"$pkgs" \
        || die "could not resolve ${ROOTS[*]}: $(grep -E '^E:' "$CACHE/resolve.err" | head -n3 | tr '\n' ' ')"
    say "$(wc -l <<<"$pkgs") packages: $(grep '^mesa-vulkan-drivers=' <<<"$pkgs")"
    mkdir -p "$CACHE/debs"
    local p missing=()
    for p in $pkgs; do
        [ -n "$(deb_of "$p")" ] || missing+=("$p")
    done
    if [ ${#missing[@]} -gt 0 ]; then
        say "download ${#missing[@]} packages into $CACHE/debs"
        (cd "$CACHE/debs" && apt-get "${APT_OPTS[@]}" download "${missing[@]}" >"$CACHE/download.log" 2>&1) \
            || die "could not fetch the packages: $(grep -E '^(E|W):' "$CACHE/download.log" | head -n3 | tr '\n' ' ')(see $CACHE/download.log)"
    fi
    local deb keep=()
    for p in $pkgs; do
        deb="$(deb_of "$p")"
        [ -n "$deb" ] || die "could not fetch $p: apt-get download left no .deb in $CACHE/debs"
        dpkg -x "$deb" "$SYSROOT" || die "dpkg -x $deb failed"
        keep+=("$deb")
    done
    # Drop the .debs of versions no longer resolved (after --force).
    for deb in "$CACHE"/debs/*.deb; do
        [[ " ${keep[*]} " == *" $deb "* ]] || rm -f "$deb"
    done
    say "extracted into $SYSROOT"
    [ -x "$LDSO" ] || die "no dynamic loader at $LDSO after extraction"
    [ -f "$LIBDIR/libvulkan_lvp.so" ] || die "no libvulkan_lvp.so in $LIBDIR after extraction"
    [ -f "$LIBDIR/libvulkan.so.1" ] || die "no libvulkan.so.1 in $LIBDIR after extraction"
    write_icd
    printf '%s\n' "$pkgs" >"$STAMP.tmp"
    mv "$STAMP.tmp" "$STAMP"
    say "done in $((SECONDS - t0)) s: $CACHE"
}

# The package's ICD json with an absolute library path.
write_icd() {
    local src
    src="$(ls "$SYSROOT"/usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -n1)" || true
    [ -n "$src" ] || die "no lvp_icd*.json in the extracted mesa-vulkan-drivers"
    sed -E "s#\"library_path\"[[:space:]]*:[[:space:]]*\"[^\"]*\"#\"library_path\": \"$LIBDIR/libvulkan_lvp.so\"#" \
        "$src" >"$ICD.tmp"
    grep -q "$LIBDIR/libvulkan_lvp.so" "$ICD.tmp" || die "could not rewrite library_path in $src"
    mv "$ICD.tmp" "$ICD"
}

# The runner must check the same layout; verify it once.
check_runner() {
    "$ROOT_DIR/tools/mesa-next-run" --check >/dev/null \
        || die "tools/mesa-next-run --check failed on the fresh cache"
}

mkdir -p "$CACHE"
exec 9>"$CACHE/lock"
flock 9 || die "could not lock $CACHE/lock"
if [ "${1:-}" = "--force" ]; then
    rm -f "$STAMP"
fi
if complete; then
    say "cache complete ($CACHE; $(grep '^mesa-vulkan-drivers=' "$STAMP"))"
    exit 0
fi
build
check_runner
