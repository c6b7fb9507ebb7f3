#!/usr/bin/env bash
# Where fram-eval's time goes (simulation, rendering, policy) for the tiny and the paper model:
# untrained checkpoints (random weights; the paper one with a random SigLIP-sized text encoder,
# since pretrained weights cannot be downloaded here), one LIBERO-Spatial task, a few episodes of
# EVAL_STEPS policy steps. Needs the simulator venv (bash scripts/setup-sim.sh).
# Writes out/bench-eval/{tiny,paper}/summary.md and prints both time lines.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=out/bench-eval
STEPS="${EVAL_STEPS:-160}"
EPISODES="${EVAL_EPISODES:-2}"
WORKERS="${EVAL_WORKERS:-2}"
cargo build --release --locked --bins
rm -rf "$OUT" && mkdir -p "$OUT"
# `init` takes the action/state statistics from the config's data: the labelled bundled sample.
./target/release/fram-label libero tests/fixtures/libero --out "$OUT/labels"
# (The sample has 3 demos: hold out 1. A config without [train] gets one.)
data() { sed -e '/^\[data\]/,$d' -e '/^val_episodes_per_task/d' -e 's/^\[train\].*/&\nval_episodes_per_task = 1/' "$1"
  grep -q '^\[train\]' "$1" || printf '[train]\nval_episodes_per_task = 1\n'
  printf '[data]\ndemos = ["tests/fixtures/libero"]\nlabels = "%s"\n' "$OUT/labels"; }
# The paper model with a random text encoder and a random ResNet (no hub downloads).
sed -e 's/^text = .*/text = { random_seed = 0 }/' -e '/^resnet = /d' configs/paper.toml > "$OUT/paper.tmp"
data "$OUT/paper.tmp" > "$OUT/paper-random.toml"
data configs/tiny.toml > "$OUT/tiny.toml"
for name in tiny paper; do
  cfg="$OUT/tiny.toml"
  [ "$name" = paper ] && cfg="$OUT/paper-random.toml"
  ./target/release/fram-train init --config "$cfg" --out "$OUT/$name-ckpt/model"
  ./target/release/fram-eval --checkpoint "$OUT/$name-ckpt/model" --suite libero_spatial --tasks 0 \
    --episodes "$EPISODES" --workers "$WORKERS" --max-steps "$STEPS" --out "$OUT/$name" > "$OUT/$name.txt"
done
for name in tiny paper; do echo "$name: $(grep '^time:' "$OUT/$name.txt")"; done
