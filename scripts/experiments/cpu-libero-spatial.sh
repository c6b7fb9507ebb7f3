#!/usr/bin/env bash
# The CPU-scale proof that fram-train learns: on one LIBERO-Spatial task, on a 2-core machine,
#   1. collect scripted-expert demos in the real simulator (seeded random resets, never the
#      benchmark's 50 init states), rendered at FRAM_RENDER px (64, the model's image size);
#   2. label them (K = 16 trajectory labels);
#   3. train FRAM (configs/cpu-spatial.toml) and −Traj (the same with variant = "minus-traj") for
#      the same number of steps, side by side (the cores split between the runs);
#   4. evaluate both at the full budget, and FRAM also at the early budget (the learning curve), on
#      the task's 50 official init states.
# Usage: bash scripts/experiments/cpu-libero-spatial.sh [TASK]       (TASK: 0..9, default 0)
# Budget knobs (environment): FRAM_DEMOS (40), FRAM_STEPS (2000), FRAM_EARLY_STEPS (1000),
#   FRAM_EPISODES (50), FRAM_WORKERS (2), FRAM_VARIANTS ("fram minus-traj"), FRAM_RENDER (64).
# Output: out/cpu-spatial/task$TASK/ (demos, labels, runs, train-*.log, evaluations, results.md).
# Re-running resumes: a collected task, finished runs (a run resumes from its last checkpoint) and
# finished episodes are kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
TASK="${1:-0}"
case "$TASK" in [0-9]) ;; *) echo "usage: $0 [TASK 0..9]" >&2; exit 2 ;; esac
DEMOS="${FRAM_DEMOS:-40}"
STEPS="${FRAM_STEPS:-2000}"
EARLY="${FRAM_EARLY_STEPS:-1000}"
EPISODES="${FRAM_EPISODES:-50}"
WORKERS="${FRAM_WORKERS:-2}"
VARIANTS="${FRAM_VARIANTS:-fram minus-traj}"
RENDER="${FRAM_RENDER:-64}"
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

# Training: the variants run side by side, the cores split between them (one thread each on two
# cores: no idle spinning in the thread pools, and both runs get the same budget).
FIRST="${VARIANTS%% *}"
N_VARIANTS=$(wc -w <<<"$VARIANTS")
THREADS=$(( $(nproc) / N_VARIANTS )); [ "$THREADS" -ge 1 ] || THREADS=1
pids=()
for v in $VARIANTS; do
  cfg="$OUT/$v.toml"
  sed -e "s|^variant = .*|variant = \"$v\"|" \
      -e "s|^demos = .*|demos = [\"$OUT/demos\"]|" \
      -e "s|^labels = .*|labels = \"$OUT/labels\"|" \
      -e "s|^checkpoint_every = .*|checkpoint_every = $EARLY|" configs/cpu-spatial.toml > "$cfg"
  run="$OUT/run-$v"
  if [ -e "$run/checkpoints/step_$(printf %08d "$STEPS")" ]; then
    stamp "$v: trained already ($run)"
    continue
  fi
  resume=()
  [ -e "$run/checkpoints/last" ] && resume=(--resume)
  stamp "training $v for $STEPS steps ($THREADS threads; log $OUT/train-$v.log)"
  RAYON_NUM_THREADS=$THREADS $BIN/fram-train --config "$cfg" --run-dir "$run" --steps "$STEPS" \
    "${resume[@]}" > "$OUT/train-$v.log" 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
for v in $VARIANTS; do $BIN/fram-train plot "$OUT/run-$v"; done
stamp "training done"

# Evaluation: every variant at the full budget; the first variant (FRAM) also at the early budget
# (the learning curve).
evals=()
for v in $VARIANTS; do
  [ "$v" = "$FIRST" ] && [ "$EARLY" != "$STEPS" ] && evals+=("$v:$EARLY")
  evals+=("$v:$STEPS")
done
for e in "${evals[@]}"; do
  v="${e%%:*}"; s="${e##*:}"
  ck="$OUT/run-$v/checkpoints/step_$(printf %08d "$s")/model"
  stamp "evaluating $v at step $s"
  $BIN/fram-eval --checkpoint "$ck" --suite libero_spatial --tasks "$TASK" \
    --episodes "$EPISODES" --workers "$WORKERS" --out "$OUT/eval-$v-$s" --video 2
done

{
  echo "# CPU LIBERO-Spatial task $TASK: $DEMOS expert demos, $EPISODES evaluation episodes"
  echo
  echo "| variant | steps | success | 95 % Wilson |"
  echo "|---|---|---|---|"
  for e in "${evals[@]}"; do
      v="${e%%:*}"; s="${e##*:}"
      python3 - "$OUT/eval-$v-$s/summary.json" "$v" "$s" <<'PY'
import json, sys
p = json.load(open(sys.argv[1]))["average"]["pooled"]
print(f"| {sys.argv[2]} | {sys.argv[3]} | {p['successes']}/{p['n']} ({100*p['successes']/max(p['n'],1):.1f} %) | [{100*p['ci_low']:.1f}, {100*p['ci_high']:.1f}] |")
PY
  done
  echo
  echo "wall time: $(( $(date +%s) - t0 )) s on $(nproc) cores"
} | tee "$OUT/results.md"
