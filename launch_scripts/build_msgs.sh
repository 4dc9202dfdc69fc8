#!/usr/bin/env bash
# Builds the ROS 2 message package gated_vla_msgs (msg/) for rclpy with pip-installed
# tooling only: no colcon, no system ROS; and, into the same prefix, control_msgs'
# GripperCommand (tests/ros/control_msgs) and tf2_msgs' TFMessage (tests/ros/tf2_msgs),
# which have no PyPI wheel, for the rclpy tests. Needs a venv with the ROS 2 Jazzy wheels
# (tests/ros/requirements.txt), cmake from pip, and a C/C++ compiler.
#
#   ROS_VENV=.venv-ros launch_scripts/build_msgs.sh [OUT_DIR]
#
# Then: export PYTHONPATH=OUT_DIR/install/lib/python3.X/site-packages
#       export LD_LIBRARY_PATH=OUT_DIR/install/lib   (launch_scripts/env.sh does both)
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV=$(realpath "${ROS_VENV:-$ROOT/.venv-ros}")
OUT=$(realpath -m "${1:-$ROOT/build/gated_vla_msgs}")
PY=$VENV/bin/python
mkdir -p "$OUT"

# The wheels' exported CMake files name the build host's Python include dirs; point them
# at this venv's interpreter and numpy (idempotent).
PYINC=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
NPINC=$("$PY" -c 'import numpy; print(numpy.get_include())')
{ grep -rlZE '/opt/python/cp3[0-9]+-cp3[0-9]+/(include|lib)' "$VENV/share" --include='*.cmake' || true; } |
    xargs -0 -r sed -i -E \
        -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/include/python3\.[0-9]+#$PYINC#g" \
        -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/lib/python3\.[0-9]+/site-packages/numpy/_core/include#$NPINC#g"

export AMENT_PREFIX_PATH=$VENV CMAKE_PREFIX_PATH=$VENV PATH=$VENV/bin:$PATH
build() { # SOURCE_DIR NAME
    local log=$OUT/$2
    cmake -S "$1" -B "$OUT/build-$2" -DCMAKE_INSTALL_PREFIX="$OUT/install" \
        -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release > "$log.cmake.log" 2>&1 ||
        { cat "$log.cmake.log"; exit 1; }
    cmake --build "$OUT/build-$2" -j "$(nproc)" > "$log.build.log" 2>&1 || { tail -50 "$log.build.log"; exit 1; }
    cmake --install "$OUT/build-$2" > /dev/null
}
build "$ROOT/msg" gated_vla_msgs
build "$ROOT/tests/ros/control_msgs" control_msgs
build "$ROOT/tests/ros/tf2_msgs" tf2_msgs
echo "gated_vla_msgs, control_msgs and tf2_msgs installed in $OUT/install"
