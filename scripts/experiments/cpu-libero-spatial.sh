#!/usr/bin/env bash
# The CPU-scale proof that fram-train learns: on one LIBERO-Spatial task, on a 2-core machine,
#   1. collect scripted-expert demos in the real simulator (seeded random resets, never the
#      benchmark's 50 init states), rendered at FRAM_RENDER px (96);
#   2. label them (K = 16 trajectory labels);
#   3. train FRAM (configs/cpu-spatial.toml) and −Traj (the same with variant = "minus-traj") for
#      the same number of steps;
#   4. evaluate both at two training budgets on the task's 50 official init states.
# Usage: bash scripts/experiments/cpu-libero-spatial.sh [TASK]       (TASK: 0..9, default 0)
# Budget knobs (environment): FRAM_DEMOS (50), FRAM_STEPS (3000), FRAM_EARLY_STEPS (1000),
#   FRAM_EPISODES (50), FRAM_WORKERS (2), FRAM_VARIANTS ("fram minus-traj"), FRAM_RENDER (96).
# Output: out/cpu-spatial/task$TASK/ (demos, labels, runs, evaluations, results.md). Re-running
# resumes: collected demos, finished runs and finished episodes are kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
TASK="${1:-0}"
case "$TASK" in [0-9]) ;; *) echo "usage: $0 [TASK 0..9]" >&2; exit 2 ;; esac
DEMOS="${FRAM_DEMOS:-50}"
STEPS="${FRAM_STEPS:-3000}"
EARLY="${FRAM_EARLY_STEPS:-1000}"
EPISODES="${FRAM_EPISODES:-50}"
WORKERS="${FRAM_WORKERS:-2}"
VARIANTS="${FRAM_VARIANTS:-fram minus-traj}"
RENDER="${FRAM_RENDER:-96}"
OUT="out/cpu-spatial/task$TASK"
bash scripts/install-deps.sh
bash scripts/setup-sim.sh
cargo build --release --locked --bins
BIN=./target/release
mkdir -p "$OUT"
t0=$(date +%s)
stamp() { echo "[$(( $(date +%s) - t0 )) s] $*"; }

stamp "collecting $DEMOS demos of libero_spatial task $TASK"
$BIN/fram-eval collect --suite libero_spatial --tasks "$TASK" --episodes "$DEMOS" --render "$RENDER" \
  --workers "$WORKERS" --out "$OUT/demos"
stamp "labelling"
$BIN/fram-label libero "$OUT/demos" --out "$OUT/labels"

for v in $VARIANTS; do
  cfg="$OUT/$v.toml"
  sed -e "s|^variant = .*|variant = \"$v\"|" \
      -e "s|^demos = .*|demos = [\"$OUT/demos\"]|" \
      -e "s|^labels = .*|labels = \"$OUT/labels\"|" \
      -e "s|^checkpoint_every = .*|checkpoint_every = $EARLY|" configs/cpu-spatial.toml > "$cfg"
  run="$OUT/run-$v"
  if [ -e "$run/checkpoints/step_$(printf %08d "$STEPS")" ]; then
    stamp "$v: trained already ($run)"
  else
    resume=()
    [ -e "$run/checkpoints/last" ] && resume=(--resume)
    stamp "training $v for $STEPS steps"
    $BIN/fram-train --config "$cfg" --run-dir "$run" --steps "$STEPS" "${resume[@]}"
    $BIN/fram-train plot "$run"
  fi
  for s in "$EARLY" "$STEPS"; do
    ck="$run/checkpoints/step_$(printf %08d "$s")/model"
    stamp "evaluating $v at step $s"
    $BIN/fram-eval --checkpoint "$ck" --suite libero_spatial --tasks "$TASK" \
      --episodes "$EPISODES" --workers "$WORKERS" --out "$OUT/eval-$v-$s" --video 2
  done
done

{
  echo "# CPU LIBERO-Spatial task $TASK: $DEMOS expert demos, $EPISODES evaluation episodes"
  echo
  echo "| variant | steps | success | 95 % Wilson |"
  echo "|---|---|---|---|"
  for v in $VARIANTS; do
    for s in "$EARLY" "$STEPS"; do
      python3 - "$OUT/eval-$v-$s/summary.json" "$v" "$s" <<'PY'
import json, sys
p = json.load(open(sys.argv[1]))["average"]["pooled"]
print(f"| {sys.argv[2]} | {sys.argv[3]} | {p['successes']}/{p['n']} ({100*p['successes']/max(p['n'],1):.1f} %) | [{100*p['ci_low']:.1f}, {100*p['ci_high']:.1f}] |")
PY
    done
  done
  echo
  echo "wall time: $(( $(date +%s) - t0 )) s on $(nproc) cores"
} | tee "$OUT/results.md"
