#!/usr/bin/env bash
# fram (candle) against PyTorch eager on the same CPU, same widths (paper preset):
#   - action chunk, batch 1, two 224 px views, text cached, 10 flow steps, f32;
#   - training step, batch 8, 224 px, f32 (forward + backward + optimiser);
#   - the tiny preset's 64 px training step (fram only: the quickstart's model).
# The two sides run in interleaved rounds (fram, PyTorch, fram, PyTorch, …; FRAM_BENCH_ROUNDS,
# default 3): on a shared VM the speed drifts by tens of percent within minutes, so each round's
# ratio compares two runs minutes apart, and the report gives every round and the median of the
# rounds' ratios. Writes target/bench/vs-torch.md (both numbers, the ratios, the load, a sgemm
# calibration line on each side, per round) and the raw outputs beside it. Not part of CI: it
# installs PyTorch (CPU use of the PyPI wheel) into .venv-torch and takes about 5 minutes per
# round on 2 cores. Run it on an otherwise idle machine.
# Usage: bash scripts/bench-vs-torch.sh
# Environment: FRAM_TORCH_REF (the reference, default ../shared/tools/torch_fram_ref.py),
#   FRAM_TORCH_VENV (.venv-torch), FRAM_BENCH_THREADS (all cores), FRAM_TORCH_PYTHON (python3.11),
#   FRAM_BENCH_ROUNDS (3), FRAM_BENCH_REPORT_ONLY=1 (rewrite vs-torch.md from the raw outputs of
#   the last run).
set -euo pipefail
cd "$(dirname "$0")/.."
REF="${FRAM_TORCH_REF:-../shared/tools/torch_fram_ref.py}"
VENV="${FRAM_TORCH_VENV:-.venv-torch}"
PY="${FRAM_TORCH_PYTHON:-python3.11}"
THREADS="${FRAM_BENCH_THREADS:-$(nproc)}"
ROUNDS="${FRAM_BENCH_ROUNDS:-3}"
OUT=target/bench
case "$ROUNDS" in ''|*[!0-9]*|0) echo "bench-vs-torch: FRAM_BENCH_ROUNDS must be a positive integer, got '$ROUNDS'" >&2; exit 1;; esac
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
  # The rounds run this binary directly: editing the sources during a run cannot rebuild it.
  BIN=$(cargo bench --locked --bench model --no-run --message-format=json \
    | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "model" and "bench" in m["target"]["kind"] and m.get("executable"):
        print(m["executable"])')
  [ -x "$BIN" ] || { echo "bench-vs-torch: cargo did not report the benchmark executable" >&2; exit 1; }
  rm -f "$OUT"/vs-torch.fram.*.json "$OUT"/vs-torch.fram.*.md "$OUT"/vs-torch.torch.*.txt
  for r in $(seq 1 "$ROUNDS"); do
    # The tiny preset is fram-only: measured in the first round.
    cases="paper/latency paper/train224"
    [ "$r" = 1 ] && cases="$cases tiny/train64"
    echo "bench-vs-torch: round $r/$ROUNDS: fram (candle), $THREADS threads"
    # shellcheck disable=SC2086
    RAYON_NUM_THREADS="$THREADS" FRAM_BENCH_JSON="$OUT/vs-torch.fram.$r.json" \
      "$BIN" --bench $cases > "$OUT/vs-torch.fram.$r.md"
    echo "bench-vs-torch: round $r/$ROUNDS: PyTorch, $THREADS threads"
    "$VENV/bin/python" "$REF" --bench --threads "$THREADS" --no-train-bf16 > "$OUT/vs-torch.torch.$r.txt"
  done
fi
python3 - "$OUT" "$THREADS" <<'PY'
import glob, json, re, sys, platform, statistics
out, threads = sys.argv[1], sys.argv[2]

def torch_figures(path):
    t = {}
    for line in open(path):
        m = re.match(r"^([\w.]+): ([-\d.eE+]+)(\s|$)", line.strip())
        if m and not line.startswith("torch_version"):
            t[m.group(1)] = float(m.group(2))
        elif line.startswith("# loadavg"):
            t["loadavg"] = " ".join(line.split(":", 1)[1].split()[:3])
        elif line.startswith("torch_version"):
            t["version"] = line.split(":", 1)[1].strip()
    return t

rounds = []
for path in sorted(glob.glob(f"{out}/vs-torch.fram.*.json"), key=lambda p: int(p.split(".")[-2])):
    r = int(path.split(".")[-2])
    tpath = f"{out}/vs-torch.torch.{r}.txt"
    try:
        fram = json.load(open(path))
        torch = torch_figures(tpath)
    except (OSError, ValueError) as e:
        sys.exit(f"bench-vs-torch: round {r}: cannot read {path} / {tpath}: {e}")
    rounds.append((r, fram, torch))
if not rounds:
    sys.exit(f"bench-vs-torch: no rounds in {out} (vs-torch.fram.N.json); run without FRAM_BENCH_REPORT_ONLY")

def pick(fram, torch):
    lat = {(l["preset"], l["image"]): l for l in fram["latency"]}
    tr = {(t["preset"], t["image"]): t for t in fram["train"]}
    chunk, step = lat.get(("paper", 224)), tr.get(("paper", 224))
    c = (chunk["chunk_ms"], torch.get("infer_b1_224.fp32.chunk_text_cached")) if chunk else None
    s = (step["step_ms"] / 1e3, torch.get("train_b8_224.fp32.step")) if step else None
    return c, s, step, tr.get(("tiny", 64))

cases = [("action chunk, paper, batch 1, 2 × 224 px, text cached, 10 flow steps", "ms", 1.0, 0),
         ("training step, paper, batch 8, 224 px", "s", 1.3, 1)]
lines = [
    "# fram (candle) vs PyTorch eager, CPU f32, same widths, interleaved rounds",
    "",
    f"{platform.processor() or platform.machine()} · {threads} threads on each side · "
    f"PyTorch {rounds[0][2].get('version', '?')} · {len(rounds)} round(s), each fram then PyTorch  ",
    "",
    "| case | rounds: fram / PyTorch = ratio | median ratio | goal | met |",
    "|---|---|---|---|---|",
]
for name, unit, goal, i in cases:
    per, ratios = [], []
    for r, fram, torch in rounds:
        pair = pick(fram, torch)[i]
        if pair and pair[0] and pair[1]:
            ratios.append(pair[0] / pair[1])
            per.append(f"{pair[0]:.{1 if unit == 'ms' else 2}f} / {pair[1]:.{1 if unit == 'ms' else 2}f} {unit} = {pair[0] / pair[1]:.2f} ×")
    if ratios:
        med = statistics.median(ratios)
        lines.append(f"| {name} | {'; '.join(per)} | **{med:.2f} ×** | ≤ {goal} × | {'yes' if med <= goal else 'no'} |")
lines.append("")
for r, fram, torch in rounds:
    tiny = pick(fram, torch)[3]
    if tiny:
        lines += [
            f"tiny preset, batch 8 at 64 px (fram only, round {r}; PyTorch has no tiny preset): "
            f"{tiny['step_ms'] / 1e3:.2f} s per step, {8e3 / tiny['step_ms']:.1f} samples/s "
            f"(goal: ≥ 3 × the 2.7 s per step of issue 12, i.e. ≤ 0.9 s).",
            "",
        ]
lines += [
    "| round | fram load (start → end) | PyTorch load (start) | sgemm 1024³ candle | sgemm 1024³ PyTorch | fwd+loss fram / PyTorch s | backward | optimiser (+ EMA, clip) |",
    "|---|---|---|---|---|---|---|---|",
]
for r, fram, torch in rounds:
    _, _, step, _ = pick(fram, torch)
    parts = ["–"] * 3
    if step and "train_b8_224.fp32.forward_loss" in torch:
        parts = [f"{step['forward_ms'] / 1e3:.2f} / {torch['train_b8_224.fp32.forward_loss']:.2f}",
                 f"{step['backward_ms'] / 1e3:.2f} / {torch['train_b8_224.fp32.backward']:.2f}",
                 f"{step['optimizer_ms'] / 1e3:.2f} / {torch['train_b8_224.fp32.clip_adam_ema']:.2f}"]
    lines.append(
        f"| {r} | {fram['load_start']} → {fram['load_end']} | {torch.get('loadavg', '?')} | "
        f"{fram['sgemm_gflops_start']:.1f} → {fram['sgemm_gflops_end']:.1f} GFLOP/s | "
        f"{torch.get('calib.sgemm1024_start', float('nan')):.1f} → {torch.get('calib.sgemm1024_end', float('nan')):.1f} GFLOP/s | "
        + " | ".join(parts) + " |")
lines += ["", "Raw outputs per round N: vs-torch.fram.N.md, vs-torch.fram.N.json, vs-torch.torch.N.txt."]
open(f"{out}/vs-torch.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "bench-vs-torch: report in $OUT/vs-torch.md"
