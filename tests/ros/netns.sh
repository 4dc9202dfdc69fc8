#!/usr/bin/env bash
# Runs a command in a private network namespace with only loopback up, so DDS discovery
# and traffic never leave this machine (needs root or unprivileged user namespaces).
#   tests/ros/netns.sh COMMAND [ARGS...]
set -euo pipefail
if [ "${GATED_VLA_IN_NETNS:-}" = 1 ]; then
    exec "$@"
fi
if [ "$(id -u)" = 0 ]; then
    exec unshare --net -- env GATED_VLA_IN_NETNS=1 bash -c 'ip link set lo up && exec "$@"' _ "$@"
fi
exec unshare --map-root-user --net -- env GATED_VLA_IN_NETNS=1 bash -c 'ip link set lo up && exec "$@"' _ "$@"
