#!/usr/bin/env bash
# Builds gvla-zenoh-bridge (launch_scripts/zenoh_bridge: a small main around the
# zenoh-plugin-ros2dds crate from crates.io, whose zenoh-bridge-ros2dds binary is not
# published there) and prints its path. Its build lives outside the clone
# ($GVLA_ZENOH_TARGET, default ~/.cache/gvla-zenoh-bridge), so a fresh clone on a machine that
# built it once (a CI runner that keeps its home) reuses it. Cyclone DDS comes
# with the `cyclors` crate, built with cmake and bound with bindgen (libclang): as root with
# apt-get they are installed, otherwise the script says what to install. A build that is
# already there and up to date takes seconds; a fresh one 7 min on 2 quiet cores (417 s from
# a clean clone, crates already downloaded; 16 min on a loaded machine).
#   launch_scripts/build_zenoh_bridge.sh
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
. "$ROOT/launch_scripts/build_deps.sh"
# What bindgen loads: libclang.so[.N] or libclang-N.so[.N]. libclang-cpp (the C++ API, which
# Debian machines often carry without libclang itself) is not it.
libclang_found() {
    local dir dirs=(/usr/lib/llvm-*/lib /usr/lib/*-linux-gnu /usr/lib /usr/local/lib)
    [[ -n ${LIBCLANG_PATH:-} ]] && dirs=("$LIBCLANG_PATH" "${dirs[@]}")
    for dir in "${dirs[@]}"; do
        compgen -G "$dir/libclang.so*" >/dev/null && return 0
        compgen -G "$dir/libclang-[0-9]*.so*" >/dev/null && return 0
    done
    return 1
}
if ! libclang_found; then
    if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
        echo "installing libclang-dev (bindgen for Cyclone DDS) with apt-get" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libclang-dev >/dev/null
    else
        echo "error: the bridge's build needs libclang: install it (Debian/Ubuntu: sudo apt-get install libclang-dev)" >&2
        exit 1
    fi
fi
TARGET=${GVLA_ZENOH_TARGET:-${XDG_CACHE_HOME:-$HOME/.cache}/gvla-zenoh-bridge}
cargo build --release --locked --quiet --manifest-path "$ROOT/launch_scripts/zenoh_bridge/Cargo.toml" --target-dir "$TARGET" >&2
echo "$TARGET/release/gvla-zenoh-bridge"
