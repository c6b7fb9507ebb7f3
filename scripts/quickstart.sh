#!/usr/bin/env bash
# Sets everything up and runs the main job on the bundled sample (tests/fixtures/libero):
#   1. labels the LIBERO demos and writes preview pictures,
#   2. trains the tiny FRAM config on them for a few minutes on CPU (curves + checkpoint),
#   3. evaluates that checkpoint in the real LIBERO simulator on the sample's task (LIBERO-Spatial
#      task 0) for a few episodes and prints the summary table (a video of the first episode).
# Output: out/quickstart/ (scratch: the training run and evaluation there are replaced on every run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/setup-sim.sh
cargo build --release --locked --bins
OUT=out/quickstart
STEPS="${FRAM_QUICKSTART_STEPS:-300}"
EPISODES="${FRAM_QUICKSTART_EPISODES:-4}"
mkdir -p "$OUT"
./target/release/fram-label libero tests/fixtures/libero --out "$OUT/labels" --preview 4
./target/release/fram-label inspect "$OUT/labels/libero_spatial_task0_demo.labels.hdf5"
./target/release/fram-label inspect "$OUT/labels/libero_spatial_task0_demo.labels.hdf5" \
  --demo 0 --frame 30 --out "$OUT/demo_0_t30.png"
rm -rf "$OUT/run"
./target/release/fram-train params --config configs/tiny.toml | tail -2
./target/release/fram-train --config configs/tiny.toml --run-dir "$OUT/run" --steps "$STEPS"
./target/release/fram-train plot "$OUT/run"
rm -rf "$OUT/eval"
./target/release/fram-eval --checkpoint "$OUT/run/checkpoints/best/model" --suite libero_spatial \
  --tasks 0 --episodes "$EPISODES" --workers 2 --video 1 --out "$OUT/eval"
echo
echo "labels:     $OUT/labels/ (previews in $OUT/labels/previews/, $OUT/demo_0_t30.png)"
echo "training:   $OUT/run/metrics.jsonl, $OUT/run/curves.png"
echo "checkpoint: $OUT/run/checkpoints/last/model (EMA weights; load with fram::policy::Policy)"
echo "evaluation: $OUT/eval/summary.md, $OUT/eval/episodes.jsonl, video in $OUT/eval/videos/"
echo
echo "What the success rate means: a few minutes of CPU training of the tiny model on 3 demos is a"
echo "smoke run of the whole pipeline; it is not expected to succeed (0 % is the normal result)."
echo "For a policy that learns a task on this CPU, run bash scripts/experiments/cpu-libero-spatial.sh"
echo "(1 h 40 min on 2 cores: FRAM succeeds in 25 of 50 episodes of LIBERO-Spatial task 0; see README.md, section 'A policy that learns')."
