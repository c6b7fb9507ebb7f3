#!/usr/bin/env bash
# Sets up what the tests need and runs every check: formatting, clippy, unit and end-to-end tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
# The simulator venvs the fram-eval tests drive: LIBERO (.venv) and LIBERO-Plus (.venv-plus).
bash scripts/setup-sim.sh
bash scripts/setup-sim.sh --plus
# ur_rtde from PyPI (.venv-ur), the independent client of the robot tests (tests/ur_rtde.rs).
bash scripts/setup-ur-rtde.sh
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy"
cargo clippy --all-targets --locked -- -D warnings
echo "== cargo test"
cargo test --locked
