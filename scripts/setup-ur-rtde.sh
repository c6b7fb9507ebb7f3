#!/usr/bin/env bash
# Sets up the independent UR client the robot tests use: a Python 3.11 venv at .venv-ur (or
# $FRAM_UR_VENV) with scripts/ur/requirements.txt (ur_rtde 1.6.5 from PyPI: RTDEReceiveInterface,
# RTDEIOInterface, DashboardClient). tests/ur_rtde.rs drives `fram-deploy`'s controller simulator
# with it through scripts/ur/ur_rtde_check.py.
# Idempotent: with an up-to-date venv (stamp = hash of the requirements + python) it only checks
# that the modules import.
#   bash scripts/setup-ur-rtde.sh          # install what is missing
#   bash scripts/setup-ur-rtde.sh --force  # rebuild the venv from scratch
# Environment: FRAM_UR_VENV (venv dir), FRAM_UR_PYTHON (interpreter, default python3.11).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FRAM_UR_VENV:-.venv-ur}"
PYTHON="${FRAM_UR_PYTHON:-python3.11}"
REQ=scripts/ur/requirements.txt
FORCE=0
for a in "$@"; do
  case "$a" in
    --force) FORCE=1 ;;
    *) echo "setup-ur-rtde: unknown option $a (use --force)" >&2; exit 2 ;;
  esac
done
command -v "$PYTHON" >/dev/null || { echo "setup-ur-rtde: $PYTHON not found (scripts/install-deps.sh installs it; or set FRAM_UR_PYTHON)" >&2; exit 1; }
STAMP="$( (cat "$REQ"; "$PYTHON" --version) | sha256sum | cut -c1-16)"
check() { "$VENV/bin/python" -c "import rtde_receive, rtde_io, dashboard_client" 2>/dev/null; }
if [ "$FORCE" = 0 ] && [ -f "$VENV/.fram-stamp" ] && [ "$(cat "$VENV/.fram-stamp")" = "$STAMP" ] && check; then
  echo "setup-ur-rtde: $VENV up to date"
  exit 0
fi
echo "setup-ur-rtde: building $VENV from $REQ"
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/pip" install --progress-bar off -r "$REQ"
check || { echo "setup-ur-rtde: ur_rtde does not import in $VENV" >&2; exit 1; }
echo "$STAMP" > "$VENV/.fram-stamp"
echo "setup-ur-rtde: $VENV ready"
