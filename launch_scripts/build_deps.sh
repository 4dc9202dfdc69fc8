#!/usr/bin/env bash
# Source me before a cargo build: the build tools the crate needs besides Rust. libjpeg-turbo
# (the RLDS JPEG round trip of image_pipeline tf_eval) is built from source by cargo, which
# needs cmake and nasm (its SIMD code: the pixels TensorFlow decodes). As root with apt-get
# (a fresh CI machine) they are installed; otherwise the script says what to install.
_gv_missing=()
for _gv_tool in cmake nasm; do
    command -v "$_gv_tool" >/dev/null || _gv_missing+=("$_gv_tool")
done
if ((${#_gv_missing[@]})); then
    if [[ $(id -u) == 0 ]] && command -v apt-get >/dev/null; then
        echo "installing ${_gv_missing[*]} (libjpeg-turbo's build) with apt-get" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${_gv_missing[@]}" >/dev/null
    else
        echo "error: the build needs ${_gv_missing[*]}: install them (Debian/Ubuntu: sudo apt-get install ${_gv_missing[*]})" >&2
        return 1 2>/dev/null || exit 1
    fi
fi
unset _gv_missing _gv_tool
