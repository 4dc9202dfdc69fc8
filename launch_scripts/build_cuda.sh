#!/usr/bin/env bash
# Builds gvla and gated_vla_node with candle's CUDA backend (the `cuda` cargo feature) into
# build/cuda/, stripped (~80 MB each, a third of it candle's kernels for sm_90a), and
# build/cuda/gvla.xz (~16 MB: what a working-tree copy to a GPU machine carries).
#
#   launch_scripts/build_cuda.sh            # the installed toolkit if nvcc is found, else PyPI's
#   CUDA_COMPUTE_CAP=89 launch_scripts/build_cuda.sh   # another GPU (default: the local GPU's, else 90)
#
# With no CUDA installed (no GPU needed): the CUDA 13.0 toolkit comes from PyPI's wheels into
# build/cuda-toolkit (1.2 GB, once), with a stand-in libcuda.so to link against; the binary
# binds to the real driver library where it runs. 13.0 exactly: a newer nvcc writes PTX that a
# 580 driver (CUDA 13.0) cannot load. The first build takes ~15-20 min on 2 cores, most of it
# candle's kernels; later ones rebuild only this crate.
#
# The binaries link libcuda.so.1, libcublas.so.13, libcublasLt.so.13, libcurand.so.10 and
# libcudart.so.13 at start-up: on the GPU machine put them on LD_LIBRARY_PATH (a PyTorch cu130
# venv has them; launch_scripts/gpu_check.sh finds them).
set -euo pipefail
cd "$(dirname "$0")/.."
. launch_scripts/build_deps.sh

toolkit_from_pypi() {
    local dest=build/cuda-toolkit
    if [[ ! -x $dest/cuda/bin/nvcc ]]; then
        echo "installing the CUDA 13.0 toolkit from PyPI into $dest" >&2
        python3 -m venv "$dest/venv"
        "$dest/venv/bin/pip" install -q --no-cache-dir \
            nvidia-cuda-nvcc==13.0.88 nvidia-nvvm==13.0.88 nvidia-cuda-crt==13.0.88 \
            nvidia-cuda-cccl==13.0.85 nvidia-cuda-runtime==13.0.96 nvidia-cuda-nvrtc==13.0.88 \
            nvidia-cublas==13.1.0.3 nvidia-curand==10.4.0.35
        local tree
        tree=$(realpath "$(ls -d "$dest"/venv/lib/python3*/site-packages/nvidia/cu13)")
        ln -sfn "$tree" "$dest/cuda"
        ln -sfn lib "$tree/lib64"   # nvcc.profile links from lib64/ and lib64/stubs
        # The wheels ship lib*.so.N only; the linker's -lcublas etc. want lib*.so.
        (cd "$tree/lib" && for l in cublas cublasLt cudart nvrtc; do ln -sf "lib$l.so.13" "lib$l.so"; done \
            && ln -sf libcurand.so.10 libcurand.so)
        # No wheel ships the driver's stub: one from cuda.h's names, every call CUDA_ERROR_NO_DEVICE,
        # SONAME libcuda.so.1 so that the binary binds to the real driver where it runs.
        mkdir -p "$tree/lib/stubs"
        gcc -E -P -I"$tree/include" "$tree/include/cuda.h" | grep -oE '\bcu[A-Z][A-Za-z0-9_]*\s*\(' \
            | tr -d ' (' | sort -u | awk '{printf "int %s(void){return 100;}\n", $1}' >"$tree/lib/stubs/libcuda_stub.c"
        gcc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$tree/lib/stubs/libcuda.so" "$tree/lib/stubs/libcuda_stub.c"
    fi
    CUDA_HOME=$(realpath "$dest/cuda")
}

if command -v nvcc >/dev/null; then
    CUDA_HOME=${CUDA_HOME:-$(dirname "$(dirname "$(command -v nvcc)")")}
    echo "using the installed CUDA toolkit at $CUDA_HOME" >&2
elif [[ -n ${CUDA_HOME:-} && -x $CUDA_HOME/bin/nvcc ]]; then
    echo "using the CUDA toolkit at $CUDA_HOME" >&2
else
    toolkit_from_pypi
fi
export CUDA_HOME PATH=$CUDA_HOME/bin:$PATH   # cudarc runs `nvcc --version`
if [[ -z ${CUDA_COMPUTE_CAP:-} ]]; then
    CUDA_COMPUTE_CAP=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d .) || true
    CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}   # no GPU to ask: H100 / H200
fi
export CUDA_COMPUTE_CAP
echo "building for compute capability $CUDA_COMPUTE_CAP with $(nvcc --version | tail -1)" >&2

export CARGO_TARGET_DIR=target/cuda
cargo build --release --features cuda --bin gvla --bin gated_vla_node
mkdir -p build/cuda
for bin in gvla gated_vla_node; do
    strip -o "build/cuda/$bin" "target/cuda/release/$bin"
done
xz -T0 -6 -f -k build/cuda/gvla
ls -l build/cuda/
echo "built: build/cuda/gvla, build/cuda/gated_vla_node (check: launch_scripts/gpu_check.sh build/cuda/gvla.xz)" >&2
