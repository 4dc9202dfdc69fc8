#!/usr/bin/env bash
# Puts the node and its robots on different networks (no multicast between them): a Zenoh
# bridge on each host carries that host's ROS 2 graph to the other over one TCP connection.
#   On the node's host:   launch_scripts/zenoh_bridge.sh node  [--listen tcp/0.0.0.0:7447]
#   On each robot's host: launch_scripts/zenoh_bridge.sh robot --connect tcp/NODE_HOST:7447 \
#                             [--namespace /robot1]
# `node` uses params/zenoh/node_host.json5, `robot` params/zenoh/robot_host.json5 (what
# crosses is listed there); other arguments go to the bridge (--help). ROS_DOMAIN_ID is the
# DDS domain on this host's side. Builds the bridge first if it is not built (~7 min once).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
case "${1:-}" in
    node | robot) side=$1; shift ;;
    *) echo "usage: $0 node|robot [--listen EP] [--connect EP] [--namespace NS]" >&2; exit 2 ;;
esac
BRIDGE=${GVLA_ZENOH_BRIDGE:-$("$ROOT/launch_scripts/build_zenoh_bridge.sh")}
exec "$BRIDGE" --config "$ROOT/params/zenoh/${side}_host.json5" "$@"
