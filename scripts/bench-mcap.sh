#!/usr/bin/env bash
# fram-label mcap against a naive Python peer on the same recording, back to back:
#   - fram: `cargo bench --bench mcap` (generates a 12 s dual-arm recording: 640x480 JPEG at
#     30 Hz per arm, joint states at 125 Hz, ~21 MB; labels it as fram-label mcap does, best of 3);
#   - Python: scripts/mcap/peer.py (mcap + mcap-ros2-support + Pillow from PyPI, in .venv-mcap):
#     decodes every message and decodes, crops and resizes every image, best of 3.
# Writes target/bench/mcap-vs-python.md. Not part of CI (it installs the Python packages).
# Usage: bash scripts/bench-mcap.sh
# Environment: FRAM_MCAP_VENV (.venv-mcap), FRAM_MCAP_PYTHON (python3.11).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${FRAM_MCAP_VENV:-.venv-mcap}"
PY="${FRAM_MCAP_PYTHON:-python3.11}"
OUT=target/bench
if ! "$VENV/bin/python" -c "import mcap, mcap_ros2, PIL" 2>/dev/null; then
  echo "bench-mcap: installing the Python peer into $VENV (PyPI)"
  command -v "$PY" >/dev/null || { echo "bench-mcap: $PY not found (set FRAM_MCAP_PYTHON)" >&2; exit 1; }
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install --progress-bar off -r scripts/mcap/requirements.txt
fi
mkdir -p "$OUT"
KEEP="$(mktemp -d)"
trap 'rm -rf "$KEEP"' EXIT
echo "bench-mcap: fram"
FRAM_MCAP_BENCH_KEEP="$KEEP" cargo bench --locked --bench mcap > "$OUT/mcap.fram.txt"
echo "bench-mcap: Python peer"
"$VENV/bin/python" scripts/mcap/peer.py "$KEEP/bench.mcap" 224 > "$OUT/mcap.python.json"
python3 - "$OUT" <<'PY'
import json, re, sys
out = sys.argv[1]
fram_txt = open(f"{out}/mcap.fram.txt").read()
row = [l for l in fram_txt.splitlines() if re.match(r"^\| [\d.]+ /", l)][0].split("|")
fram_best = float(row[2])
rec = [l for l in fram_txt.splitlines() if l.startswith("Recording:")][0]
py = json.load(open(f"{out}/mcap.python.json"))
seconds = 12.0
lines = [
    "# fram-label mcap vs a Python peer (same recording, back to back)",
    "",
    rec,
    "",
    "| pipeline | best of 3 s | × real time |",
    "|---|---|---|",
    f"| fram-label mcap (labels + training data, all cores) | {fram_best:.2f} | {seconds / fram_best:.1f} |",
    f"| Python: mcap + mcap-ros2-support + Pillow, every message and image decoded, cropped, resized (1 thread, nothing written) | {py['best_s']:.2f} | {seconds / py['best_s']:.1f} |",
    "",
    f"Python read {py['messages']} messages and {py['images']} images.",
]
open(f"{out}/mcap-vs-python.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
