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
if ! compgen -G "/usr/lib/llvm-*/lib/libclang.so*" >/dev/null && ! compgen -G "/usr/lib/*/libclang*.so*" >/dev/null; then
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
