#!/usr/bin/env bash
# Sets up the independent reader of fram-train's TensorBoard event files: a Python 3.11 venv at
# .venv-tb (or $FRAM_TB_VENV) with scripts/tensorboard/requirements.txt (the `tensorboard`
# package from PyPI). tests/train.rs reads a run's events back with its EventAccumulator through
# scripts/tensorboard/read_events.py.
# Idempotent (scripts/setup-pyvenv.sh):
#   bash scripts/setup-tensorboard.sh          # install what is missing
#   bash scripts/setup-tensorboard.sh --force  # rebuild the venv from scratch
# Environment: FRAM_TB_VENV (venv dir), FRAM_TB_PYTHON (interpreter, default python3.11).
exec bash "$(dirname "$0")/setup-pyvenv.sh" setup-tensorboard "${FRAM_TB_VENV:-.venv-tb}" \
  "${FRAM_TB_PYTHON:-python3.11}" scripts/tensorboard/requirements.txt \
  "from tensorboard.backend.event_processing import event_accumulator" "$@"
