#!/usr/bin/env bash
# Sets up the independent UR client the robot tests use: a Python 3.11 venv at .venv-ur (or
# $FRAM_UR_VENV) with scripts/ur/requirements.txt (ur_rtde 1.6.5 from PyPI: RTDEReceiveInterface,
# RTDEIOInterface, DashboardClient). tests/ur_rtde.rs drives `fram-deploy`'s controller simulator
# with it through scripts/ur/ur_rtde_check.py.
# Idempotent (scripts/setup-pyvenv.sh):
#   bash scripts/setup-ur-rtde.sh          # install what is missing
#   bash scripts/setup-ur-rtde.sh --force  # rebuild the venv from scratch
# Environment: FRAM_UR_VENV (venv dir), FRAM_UR_PYTHON (interpreter, default python3.11).
exec bash "$(dirname "$0")/setup-pyvenv.sh" setup-ur-rtde "${FRAM_UR_VENV:-.venv-ur}" \
  "${FRAM_UR_PYTHON:-python3.11}" scripts/ur/requirements.txt \
  "import rtde_receive, rtde_io, dashboard_client" "$@"
