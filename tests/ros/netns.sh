#!/usr/bin/env bash
# Runs a command in a private network namespace with only loopback up, so DDS discovery
# and traffic never leave this machine (needs root or unprivileged user namespaces). The
# crates the build needs are fetched before, outside it.
# Loopback gets multicast and a multicast route: RustDDS joins its discovery group only on a
# multicast interface and leaves it through the route at exit (an ERROR line without one).
#   tests/ros/netns.sh COMMAND [ARGS...]
set -euo pipefail
if [ "${GATED_VLA_IN_NETNS:-}" = 1 ]; then
    exec "$@"
fi
# No registry is reachable inside: the build tools and every crate come first (a fresh
# clone's `tests/ros/netns.sh launch_scripts/demo.sh` builds in there).
ROOT=$(cd "$(dirname "$0")/../.." && pwd)
(cd "$ROOT" && . launch_scripts/build_deps.sh && cargo fetch --quiet)
if [ "$(id -u)" = 0 ]; then
    exec unshare --net -- env GATED_VLA_IN_NETNS=1 bash -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"' _ "$@"
fi
exec unshare --map-root-user --net -- env GATED_VLA_IN_NETNS=1 bash -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"' _ "$@"
