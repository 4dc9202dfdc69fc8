# Sourced from the repository root: the venv with LIBERO (and rclpy for the bridge) from PyPI
# ($LIBERO_VENV, default .venv-libero), installed from launch_scripts/libero_requirements.txt
# (which includes tests/ros/requirements.txt) when either file changed. Headless rendering on
# EGL (Mesa's llvmpipe on a machine without a GPU).
export LIBERO_VENV=${LIBERO_VENV:-$(pwd)/.venv-libero}
export MUJOCO_GL=${MUJOCO_GL:-egl}
# MuJoCo renders on EGL through Mesa (llvmpipe without a GPU): as root with apt-get (a fresh
# CI machine) its libraries are installed when missing; otherwise the bridge says what is.
if ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
    if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
        echo "installing libegl1 libegl-mesa0 libgl1-mesa-dri (LIBERO's headless rendering) with apt-get" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
    fi
fi
if [ ! -x "$LIBERO_VENV/bin/python" ]; then
    python3 -m venv "$LIBERO_VENV"
fi
_libero_reqs=$(cat launch_scripts/libero_requirements.txt tests/ros/requirements.txt)
if [ "$_libero_reqs" != "$(cat "$LIBERO_VENV/.gated_vla_requirements" 2>/dev/null)" ]; then
    "$LIBERO_VENV/bin/pip" install --quiet --disable-pip-version-check \
        -r launch_scripts/libero_requirements.txt
    printf '%s' "$_libero_reqs" > "$LIBERO_VENV/.gated_vla_requirements"
fi
unset _libero_reqs
