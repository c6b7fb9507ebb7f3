#!/usr/bin/env bash
# Sets up the independent reader of fram-train's TensorBoard event files: a Python 3.11 venv at
# .venv-tb (or $FRAM_TB_VENV) with scripts/tensorboard/requirements.txt (the `tensorboard`
# package from PyPI). tests/train.rs reads a run's events back with its EventAccumulator through
# scripts/tensorboard/read_events.py.
# Idempotent: with an up-to-date venv (stamp = hash of the requirements + python) it only checks
# that the modules import.
#   bash scripts/setup-tensorboard.sh          # install what is missing
#   bash scripts/setup-tensorboard.sh --force  # rebuild the venv from scratch
# Environment: FRAM_TB_VENV (venv dir), FRAM_TB_PYTHON (interpreter, default python3.11).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FRAM_TB_VENV:-.venv-tb}"
PYTHON="${FRAM_TB_PYTHON:-python3.11}"
REQ=scripts/tensorboard/requirements.txt
FORCE=0
for a in "$@"; do
  case "$a" in
    --force) FORCE=1 ;;
    *) echo "setup-tensorboard: unknown option $a (use --force)" >&2; exit 2 ;;
  esac
done
command -v "$PYTHON" >/dev/null || { echo "setup-tensorboard: $PYTHON not found (scripts/install-deps.sh installs it; or set FRAM_TB_PYTHON)" >&2; exit 1; }
STAMP="$( (cat "$REQ"; "$PYTHON" --version) | sha256sum | cut -c1-16)"
check() { "$VENV/bin/python" -c "from tensorboard.backend.event_processing import event_accumulator" 2>/dev/null; }
if [ "$FORCE" = 0 ] && [ -f "$VENV/.fram-stamp" ] && [ "$(cat "$VENV/.fram-stamp")" = "$STAMP" ] && check; then
  echo "setup-tensorboard: $VENV up to date"
  exit 0
fi
echo "setup-tensorboard: building $VENV from $REQ"
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install --progress-bar off -r "$REQ"
check || { echo "setup-tensorboard: tensorboard does not import in $VENV" >&2; exit 1; }
echo "$STAMP" > "$VENV/.fram-stamp"
echo "setup-tensorboard: $VENV ready"
