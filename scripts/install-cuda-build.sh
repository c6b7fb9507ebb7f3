#!/usr/bin/env bash
# Installs what `cargo build --features cuda` needs on a machine with no GPU and no CUDA install,
# all from PyPI, into .venv-cuda (nothing system-wide):
#   - the CUDA 13.0 compiler (nvcc + nvvm + crt), runtime, headers, and the cuBLAS/cuBLASLt,
#     cuRAND and NVRTC libraries that candle's cudarc links against (`dynamic-linking`);
#   - .venv-cuda/link/: the unversioned names the linker asks for (libcublas.so → .so.13, …)
#     and a link-time stub of the driver library, libcuda.so (SONAME libcuda.so.1). The stub
#     only satisfies the linker: at run time the binary loads the real libcuda.so.1 that comes
#     with the NVIDIA driver on the GPU machine (scripts/gpu-check.sh);
#   - .venv-cuda/env.sh, to source before cargo: CUDA_HOME/CUDA_PATH/CUDA_ROOT, PATH (nvcc),
#     LIBRARY_PATH (the link directory), CUDA_COMPUTE_CAP (default 90: H100/H200, sm_90; set
#     FRAM_CUDA_COMPUTE_CAP before running this script for another card), CUDARC_CUDA_VERSION,
#     CMAKE (a PyPI CMake, for `--features hdf5-static`), CUDAFORGE_THREADS (all cores).
# Idempotent. Usage:
#   bash scripts/install-cuda-build.sh && source .venv-cuda/env.sh && cargo build --release --features cuda
# Environment: FRAM_CUDA_VENV (.venv-cuda), FRAM_CUDA_PYTHON (python3.11, else python3),
#   FRAM_CUDA_COMPUTE_CAP (90).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FRAM_CUDA_VENV:-.venv-cuda}"
CAP="${FRAM_CUDA_COMPUTE_CAP:-90}"
PY="${FRAM_CUDA_PYTHON:-}"
if [ -z "$PY" ]; then
  if command -v python3.11 >/dev/null 2>&1; then PY=python3.11; else PY=python3; fi
fi
case "$CAP" in
  ''|*[!0-9]*) echo "install-cuda-build: FRAM_CUDA_COMPUTE_CAP must be digits like 90 or 80, not '$CAP'" >&2; exit 2 ;;
esac

# The 13.0 series, to match driver 580 on the GPU machines (the driver runs code built with a
# toolkit no newer than its own CUDA version). nvcc's own dependencies (nvvm: cicc, crt
# headers) are pinned too: left free, pip takes the newest, whose PTX (ISA 9.5 for 13.5) neither
# the 13.0 ptxas nor driver 580 reads.
REQS=(
  "nvidia-cuda-nvcc==13.0.*"
  "nvidia-nvvm==13.0.*"
  "nvidia-cuda-crt==13.0.*"
  "nvidia-cuda-runtime==13.0.*"
  "nvidia-cuda-nvrtc==13.0.*"
  "nvidia-cuda-cccl==13.0.*"
  "nvidia-cublas==13.0.*"
  "nvidia-curand==10.4.0.*"
  # HDF5 from source for the static link of the GPU binary (scripts/gpu-check.sh build) needs
  # CMake >= 3.26; Debian 12 ships 3.25.
  "cmake==3.31.*"
)

if [ ! -x "$VENV/bin/python" ]; then
  command -v "$PY" >/dev/null || { echo "install-cuda-build: $PY not found (set FRAM_CUDA_PYTHON)" >&2; exit 1; }
  command -v cc >/dev/null || { echo "install-cuda-build: no C compiler (cc) for the driver stub: apt-get install gcc" >&2; exit 1; }
  echo "install-cuda-build: making $VENV ($PY)"
  "$PY" -m venv "$VENV"
fi
if ! "$VENV/bin/python" - "${REQS[@]}" <<'PY' 2>/dev/null; then
import sys
from importlib.metadata import version
# Every requirement installed, in its series.
for r in sys.argv[1:]:
    name, want = r.split("==")
    if not version(name).startswith(want.rstrip("*")):
        sys.exit(1)
PY
  echo "install-cuda-build: installing the CUDA 13.0 wheels (PyPI, ~650 MB download)"
  "$VENV/bin/python" -m pip install --quiet --progress-bar off "${REQS[@]}"
fi

SITE="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
ROOT="$SITE/nvidia/cu13"
for f in bin/nvcc include/cuda.h include/cuda_runtime.h lib/libcudart.so.13 lib/libcublas.so.13 \
         lib/libcublasLt.so.13 lib/libnvrtc.so.13 lib/libcurand.so.10; do
  [ -e "$ROOT/$f" ] || { echo "install-cuda-build: $ROOT/$f is missing after pip install; remove $VENV and rerun" >&2; exit 1; }
done
# nvcc finds cicc through nvvm/, which the nvvm wheel puts next to bin/.
[ -x "$ROOT/nvvm/bin/cicc" ] || { echo "install-cuda-build: $ROOT/nvvm/bin/cicc is missing (nvidia-nvvm wheel)" >&2; exit 1; }

LINK="$(cd "$VENV" && pwd)/link"
mkdir -p "$LINK"
for pair in cudart:libcudart.so.13 cublas:libcublas.so.13 cublasLt:libcublasLt.so.13 \
            nvrtc:libnvrtc.so.13 curand:libcurand.so.10; do
  ln -sfn "$ROOT/lib/${pair#*:}" "$LINK/lib${pair%%:*}.so"
done

# The driver stub: one function per entry point cudarc's driver bindings declare. Each returns
# CUDA_ERROR_STUB_LIBRARY (34) should it ever be loaded by mistake.
if [ ! -e "$LINK/libcuda.so" ]; then
  CUDARC="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.* 2>/dev/null | sort -V | tail -1 || true)"
  if [ -z "$CUDARC" ]; then
    echo "install-cuda-build: fetching crates (cargo fetch) for cudarc's driver bindings"
    cargo fetch --locked
    CUDARC="$(ls -d "${CARGO_HOME:-$HOME/.cargo}"/registry/src/*/cudarc-0.19.* | sort -V | tail -1)"
  fi
  STUB="$(mktemp -d)"
  grep -ho 'pub unsafe fn cu[A-Za-z0-9_]*' "$CUDARC/src/driver/sys/mod.rs" | awk '{print $4}' | sort -u \
    | awk '{printf "int %s(void) { return 34; }\n", $1}' > "$STUB/stub.c"
  n=$(wc -l < "$STUB/stub.c")
  [ "$n" -gt 100 ] || { echo "install-cuda-build: found only $n driver entry points in $CUDARC" >&2; exit 1; }
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$LINK/libcuda.so" "$STUB/stub.c"
  rm -rf "$STUB"
  echo "install-cuda-build: driver link stub with $n entry points"
fi

cat > "$VENV/env.sh" <<EOF
# Made by scripts/install-cuda-build.sh: the environment of \`cargo build --features cuda\`.
export CUDA_HOME="$ROOT" CUDA_PATH="$ROOT" CUDA_ROOT="$ROOT"
export PATH="$ROOT/bin:\$PATH"
export LIBRARY_PATH="$LINK\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export CUDA_COMPUTE_CAP="\${CUDA_COMPUTE_CAP:-$CAP}"
export CUDARC_CUDA_VERSION=13000
export CMAKE="$(cd "$VENV" && pwd)/bin/cmake"
# candle-kernels' build compiles its .cu files with half the cores by default; all of them here.
export CUDAFORGE_THREADS="\${CUDAFORGE_THREADS:-\$(nproc)}"
EOF
echo "install-cuda-build: ready; now: source $VENV/env.sh && cargo build --release --features cuda"
"$ROOT/bin/nvcc" --version | tail -2
