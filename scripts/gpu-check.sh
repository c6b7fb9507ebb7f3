#!/usr/bin/env bash
# The CUDA proof in two halves: build here (no GPU needed), run there (no Rust, no internet).
#
#   bash scripts/gpu-check.sh build
#       Here: installs the CUDA 13.0 build kit and CMake (scripts/install-cuda-build.sh), builds
#       fram-train with --features cuda,hdf5-static for sm_${FRAM_CUDA_COMPUTE_CAP:-90}
#       (H100/H200; HDF5 linked in, since GPU machines lack libhdf5), strips and gzips it into
#       target/gpu/fram-train.gz (the one file a GPU machine needs besides the working tree:
#       carry target/gpu).
#
#   bash scripts/gpu-check.sh run [OUT]
#       On the GPU machine, from the working tree + target/gpu/fram-train: finds the CUDA 13
#       runtime libraries there (the PyTorch environment's nvidia/* wheels, or a CUDA install),
#       puts them on LD_LIBRARY_PATH, prints the device, the driver and the libraries the binary
#       resolves, then runs `fram-train device-check` (parity with the CPU in f32 and bf16,
#       50-step bf16 training of the paper preset on the bundled fixture at batch 8 and 64,
#       chunk latency) and, when PyTorch with CUDA is there, the PyTorch reference of the same
#       widths on the same card. Writes OUT/gpu-check.md (OUT: $OUT, else target/gpu-check).
#       Exit status: that of the device check (1 when a comparison or a training run failed).
#
# Environment (run): FRAM_GPU_BIN (an unpacked binary instead of target/gpu/fram-train.gz), FRAM_GPU_PYTHON (python3),
#   FRAM_TORCH_REF (torch_fram_ref.py: default target/gpu/, where `build` copies it from
#   ../shared/tools/, else ../shared/tools/ or shared/tools/),
#   FRAM_GPU_STEPS (50), FRAM_GPU_BATCHES (8,64), FRAM_GPU_LIBS (extra library folders),
#   FRAM_GPU_CONFIG (configs/paper.toml), FRAM_GPU_LATENCY_RUNS (30), FRAM_GPU_DEVICE (cuda).
# A rehearsal on the CPU, with the CPU build:
#   FRAM_GPU_BIN=target/release/fram-train FRAM_GPU_DEVICE=cpu FRAM_GPU_CONFIG=configs/tiny.toml \
#     FRAM_GPU_STEPS=12 FRAM_GPU_BATCHES=4 bash scripts/gpu-check.sh run /tmp/rehearsal
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-}"

build() {
  bash scripts/install-cuda-build.sh
  # shellcheck disable=SC1091
  source .venv-cuda/env.sh
  echo "gpu-check: cargo build --release --features cuda,hdf5-static --bin fram-train (sm_$CUDA_COMPUTE_CAP)"
  cargo build --release --locked --features cuda,hdf5-static --bin fram-train --target-dir target/cuda
  mkdir -p target/gpu
  strip -o target/gpu/fram-train target/cuda/release/fram-train
  gzip -f -9 target/gpu/fram-train
  # The PyTorch reference of the same widths travels with the binary when it is here.
  if [ -f ../shared/tools/torch_fram_ref.py ]; then cp ../shared/tools/torch_fram_ref.py target/gpu/; fi
  ls -l target/gpu/fram-train.gz
  echo "gpu-check: built; carry target/gpu to the GPU machine and run there: bash scripts/gpu-check.sh run"
}

# Folders holding one of the sonames the binary needs, from the usual places.
find_libs() {
  local py="${FRAM_GPU_PYTHON:-python3}" roots=()
  if command -v "$py" >/dev/null 2>&1; then
    while IFS= read -r d; do [ -d "$d" ] && roots+=("$d"); done < <("$py" - <<'PY' 2>/dev/null
import site, sys, sysconfig
for p in sorted(set(site.getsitepackages() + [site.getusersitepackages(), sysconfig.get_paths()["purelib"]])):
    print(p + "/nvidia")
PY
    )
  fi
  for d in /usr/local/cuda/lib64 /usr/local/cuda-13*/lib64 /opt/conda/lib /usr/lib/x86_64-linux-gnu ${FRAM_GPU_LIBS:+${FRAM_GPU_LIBS//:/ }}; do
    [ -d "$d" ] && roots+=("$d")
  done
  local so
  for so in "$@"; do
    find "${roots[@]}" -maxdepth 4 -name "$so" -printf '%h\n' 2>/dev/null | head -1
  done | sort -u
}

run() {
  local out="${1:-${OUT:-target/gpu-check}}"
  local bin="${FRAM_GPU_BIN:-}"
  if [ -z "$bin" ]; then
    [ -f target/gpu/fram-train.gz ] || { echo "gpu-check: target/gpu/fram-train.gz not found: build it first with 'bash scripts/gpu-check.sh build' and carry target/gpu" >&2; exit 2; }
    bin="${TMPDIR:-/tmp}/fram-gpu-check-bin/fram-train"
    mkdir -p "$(dirname "$bin")"
    gzip -dc target/gpu/fram-train.gz > "$bin"
    chmod +x "$bin"
  fi
  [ -x "$bin" ] || { echo "gpu-check: $bin is not an executable" >&2; exit 2; }
  mkdir -p "$out"
  local report="$out/gpu-check.md" log="$out/gpu-check.log"
  : > "$log"
  # The CUDA sonames the binary links (libcuda.so.1 comes with the driver), plus what readelf
  # reads from the binary where binutils are installed.
  local needed=(libcublas.so.13 libcublasLt.so.13 libcudart.so.13 libcurand.so.10 libnvrtc.so.13)
  if command -v readelf >/dev/null 2>&1; then
    mapfile -t -O "${#needed[@]}" needed < <(readelf -d "$bin" | sed -n 's/.*Shared library: \[\(lib\(cu\|nvrtc\)[^]]*\)\].*/\1/p' | grep -v '^libcuda\.so')
  fi
  local dirs
  dirs="$(find_libs "${needed[@]}" libnvrtc-builtins.so.13.0 | paste -sd:)"
  export LD_LIBRARY_PATH="${dirs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  {
    echo "# fram GPU check"
    echo
    echo "Run $(date -u +%Y-%m-%dT%H:%MZ) on $(hostname) ($(. /etc/os-release 2>/dev/null && echo "$PRETTY_NAME"), $(ldd --version | head -1)), binary \`$bin\` ($(du -h "$bin" | cut -f1))."
    echo
    echo '```'
    nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv 2>&1 || echo "nvidia-smi: not available"
    echo
    echo "libraries the binary resolves (LD_LIBRARY_PATH=$LD_LIBRARY_PATH):"
    ldd "$bin" | grep -E 'lib(cuda|cublas|curand|nvrtc|cudart)' || true
    echo '```'
    echo
  } > "$report"
  cat "$report"
  if ldd "$bin" | grep -q 'not found'; then
    echo "gpu-check: libraries not found:" >&2
    ldd "$bin" | grep 'not found' | tee -a "$report" >&2
    exit 1
  fi
  local rc=0
  rm -f "$out/fram/device-check.md"
  timeout 420 "$bin" device-check --device "${FRAM_GPU_DEVICE:-cuda}" --config "${FRAM_GPU_CONFIG:-configs/paper.toml}" \
    --latency-runs "${FRAM_GPU_LATENCY_RUNS:-30}" \
    --data tests/fixtures/libero --out "$out/fram" --work "${TMPDIR:-/tmp}/fram-gpu-check" \
    --steps "${FRAM_GPU_STEPS:-50}" --batches "${FRAM_GPU_BATCHES:-8,64}" 2>&1 | tee -a "$log" || rc=${PIPESTATUS[0]}
  if [ -f "$out/fram/device-check.md" ]; then
    sed 's/^# /## /; s/^## \([A-Z]\)/### \1/' "$out/fram/device-check.md" >> "$report"
  else
    echo "fram-train device-check stopped (exit $rc) before its report; see gpu-check.log" >> "$report"
  fi
  torch_reference "$out" "$report" || true
  echo "gpu-check: wrote $report (device check exit $rc)"
  exit "$rc"
}

# The PyTorch reference of the same widths on the same card, and the ratios.
torch_reference() {
  local out="$1" report="$2" py="${FRAM_GPU_PYTHON:-python3}" ref="${FRAM_TORCH_REF:-}"
  if [ -z "$ref" ]; then
    for c in target/gpu/torch_fram_ref.py ../shared/tools/torch_fram_ref.py shared/tools/torch_fram_ref.py; do
      [ -f "$c" ] && { ref="$c"; break; }
    done
  fi
  {
    echo
    echo "## PyTorch on the same card"
    echo
  } >> "$report"
  if [ -z "$ref" ] || ! "$py" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "Not measured: torch_fram_ref.py (${ref:-not found}) or PyTorch with CUDA ($py) is missing." >> "$report"
    return 0
  fi
  local batch="${FRAM_GPU_BATCHES##*,}"; batch="${batch:-64}"
  timeout 150 "$py" -u "$ref" --bench --device cuda --train-batch "$batch" > "$out/torch.txt" 2>&1 || true
  "$py" - "$out/torch.txt" "$out/fram/device-check.md" "$batch" >> "$report" <<'PY'
import re, sys
torch_txt, fram_md, batch = open(sys.argv[1]).read(), sys.argv[2], sys.argv[3]
t = dict(re.findall(r"^([\w.]+): ([-\d.e+]+)", torch_txt, re.M))
try:
    md = open(fram_md).read()
except OSError:
    md = ""
lat = dict(re.findall(r"^\| (F32|BF16) \| ([\d.]+) \|", md, re.M))
tr = {(b, d): float(s) for b, d, s in re.findall(r"^\| (\d+) \| (BF16|F32) \| \d+ \| [^|]+ \| ([\d.]+) \|", md, re.M)}
print(f"`{torch_txt.splitlines()[0] if torch_txt else ''}` … ({len(t)} figures, raw output in torch.txt)\n")
print("| quantity | fram | PyTorch | fram / PyTorch |\n|---|---|---|---|")
def row(name, f, p, unit, lower_better=True):
    if f is None or p is None:
        print(f"| {name} | {f if f is not None else '-'} | {p if p is not None else '-'} | - |"); return
    ratio = f / p if lower_better else p / f
    print(f"| {name} | {f:.2f} {unit} | {p:.2f} {unit} | {ratio:.2f}× {'time' if lower_better else 'time per sample'} |")
g = lambda k: float(t[k]) if k in t else None
row("chunk, batch 1, f32", float(lat["F32"]) if "F32" in lat else None, g("infer_b1_224.fp32.chunk_text_cached"), "ms")
row("chunk, batch 1, bf16 (autocast)", float(lat["BF16"]) if "BF16" in lat else None, g("infer_b1_224.bf16.chunk_text_cached"), "ms")
row(f"training, batch {batch}, bf16 (fram: whole fram-train loop with data; PyTorch: model step on a fixed batch)",
    tr.get((batch, "BF16")), g(f"train_b{batch}_224.bf16.throughput"), "samples/s", lower_better=False)
PY
}

case "$mode" in
  build) build ;;
  run) shift; run "$@" ;;
  *) echo "usage: bash scripts/gpu-check.sh build | run [OUT]" >&2; exit 2 ;;
esac
