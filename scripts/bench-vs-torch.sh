#!/usr/bin/env bash
# fram (candle) against PyTorch eager on the same CPU, run back to back, same widths (paper preset):
#   - action chunk, batch 1, two 224 px views, text cached, 10 flow steps, f32;
#   - training step, batch 8, 224 px, f32 (forward + backward + optimiser);
#   - the tiny preset's 64 px training step (fram only: the quickstart's model).
# Writes target/bench/vs-torch.md (both numbers, the ratios, the load, a sgemm calibration line on
# each side) and the raw outputs beside it. Not part of CI: it installs PyTorch (CPU use of the
# PyPI wheel) into .venv-torch and takes about 10 minutes on 2 cores. Run it on an idle machine:
# only ratios from one run mean anything.
# Usage: bash scripts/bench-vs-torch.sh
# Environment: FRAM_TORCH_REF (the reference, default ../shared/tools/torch_fram_ref.py),
#   FRAM_TORCH_VENV (.venv-torch), FRAM_BENCH_THREADS (all cores), FRAM_TORCH_PYTHON (python3.11),
#   FRAM_BENCH_REPORT_ONLY=1 (rewrite vs-torch.md from the raw outputs of the last run).
set -euo pipefail
cd "$(dirname "$0")/.."
REF="${FRAM_TORCH_REF:-../shared/tools/torch_fram_ref.py}"
VENV="${FRAM_TORCH_VENV:-.venv-torch}"
PY="${FRAM_TORCH_PYTHON:-python3.11}"
THREADS="${FRAM_BENCH_THREADS:-$(nproc)}"
OUT=target/bench
[ -f "$REF" ] || { echo "bench-vs-torch: no PyTorch reference at $REF (set FRAM_TORCH_REF)" >&2; exit 1; }
if ! "$VENV/bin/python" -c "import torch, numpy" 2>/dev/null; then
  echo "bench-vs-torch: installing PyTorch into $VENV (PyPI)"
  command -v "$PY" >/dev/null || { echo "bench-vs-torch: $PY not found (set FRAM_TORCH_PYTHON)" >&2; exit 1; }
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install --progress-bar off torch numpy
fi
mkdir -p "$OUT"
if [ "${FRAM_BENCH_REPORT_ONLY:-0}" != 1 ]; then
  echo "bench-vs-torch: building the benchmark"
  cargo bench --locked --bench model --no-run
  echo "bench-vs-torch: fram (candle), $THREADS threads"
  RAYON_NUM_THREADS="$THREADS" FRAM_BENCH_JSON="$OUT/vs-torch.fram.json" \
    cargo bench --locked --bench model -- paper/latency paper/train224 tiny/train64 > "$OUT/vs-torch.fram.md"
  echo "bench-vs-torch: PyTorch, $THREADS threads"
  "$VENV/bin/python" "$REF" --bench --threads "$THREADS" --no-train-bf16 > "$OUT/vs-torch.torch.txt"
fi
python3 - "$OUT" "$THREADS" <<'PY'
import json, re, sys, platform
out, threads = sys.argv[1], sys.argv[2]
fram = json.load(open(f"{out}/vs-torch.fram.json"))
torch = {}
for line in open(f"{out}/vs-torch.torch.txt"):
    m = re.match(r"^([\w.]+): ([-\d.eE+]+)(\s|$)", line.strip())
    if m and not line.startswith("torch_version"):
        torch[m.group(1)] = float(m.group(2))
    elif line.startswith("# loadavg"):
        torch["loadavg"] = " ".join(line.split(":", 1)[1].split()[:3])
    elif line.startswith("torch_version"):
        torch["version"] = line.split(":", 1)[1].strip()
lat = {(l["preset"], l["image"]): l for l in fram["latency"]}
tr = {(t["preset"], t["image"]): t for t in fram["train"]}
rows = []
def row(case, f, t, unit, goal):
    ratio = f / t if f and t else float("nan")
    ok = "yes" if ratio <= goal else "no"
    rows.append(f"| {case} | {f:.1f} {unit} | {t:.1f} {unit} | {ratio:.2f} × | ≤ {goal} × | {ok} |")
chunk = lat.get(("paper", 224))
if chunk and "infer_b1_224.fp32.chunk_text_cached" in torch:
    row("action chunk, paper, batch 1, 2 × 224 px, text cached, 10 flow steps", chunk["chunk_ms"],
        torch["infer_b1_224.fp32.chunk_text_cached"], "ms", 1.0)
step = tr.get(("paper", 224))
if step and "train_b8_224.fp32.step" in torch:
    row("training step, paper, batch 8, 224 px", step["step_ms"] / 1e3,
        torch["train_b8_224.fp32.step"], "s", 1.3)
lines = [
    "# fram (candle) vs PyTorch eager, CPU f32, same widths, run back to back",
    "",
    f"{platform.processor() or platform.machine()} · {threads} threads on each side · "
    f"PyTorch {torch.get('version', '?')}  ",
    f"load average: fram start {fram['load_start']}, end {fram['load_end']}; PyTorch start "
    f"{torch.get('loadavg', '?')}  ",
    f"sgemm 1024³ calibration: candle {fram['sgemm_gflops_start']:.1f} → {fram['sgemm_gflops_end']:.1f} "
    f"GFLOP/s; PyTorch {torch.get('calib.sgemm1024_start', float('nan')):.1f} → "
    f"{torch.get('calib.sgemm1024_end', float('nan')):.1f} GFLOP/s",
    "",
    "| case | fram | PyTorch | fram / PyTorch | goal | met |",
    "|---|---|---|---|---|---|",
    *rows,
    "",
]
tiny = tr.get(("tiny", 64))
if tiny:
    lines += [
        f"tiny preset, batch 8 at 64 px (fram only; PyTorch has no tiny preset): "
        f"{tiny['step_ms'] / 1e3:.2f} s per step, {8e3 / tiny['step_ms']:.1f} samples/s "
        f"(goal: ≥ 3 × the 2.7 s per step of issue 12, i.e. ≤ 0.9 s).",
        "",
    ]
if step and "train_b8_224.fp32.forward_loss" in torch:
    lines += [
        "| training step part | fram s | PyTorch s |",
        "|---|---|---|",
        f"| forward + loss | {step['forward_ms'] / 1e3:.2f} | {torch['train_b8_224.fp32.forward_loss']:.2f} |",
        f"| backward | {step['backward_ms'] / 1e3:.2f} | {torch['train_b8_224.fp32.backward']:.2f} |",
        f"| optimiser (+ EMA, clip on the PyTorch side) | {step['optimizer_ms'] / 1e3:.2f} | "
        f"{torch['train_b8_224.fp32.clip_adam_ema']:.2f} |",
        "",
    ]
lines.append("Raw outputs: vs-torch.fram.md, vs-torch.fram.json, vs-torch.torch.txt.")
open(f"{out}/vs-torch.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "bench-vs-torch: report in $OUT/vs-torch.md"
