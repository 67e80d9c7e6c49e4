#!/usr/bin/env bash
# The camera benchmark: recordings of sim-fixtures/torso-01 (two D415-like
# playback devices, 60 frames at 30 Hz, made by scripts/make_recordings.py),
# then `pleura bench-cameras` on them: raw / aligned / median-of-5, host time
# per view and wall time per capture, in one run. Needs scripts/setup.sh
# (the release binary with the realsense feature, the rs-venv).
#   scripts/bench_cameras.sh [CAPTURES]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${PLEURA_RS_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/rs-venv}"
OUT=target/bench-cameras
rm -rf "$OUT"
"$VENV/bin/python" scripts/make_recordings.py sim-fixtures/torso-01 "$OUT" --frames 60
python3 - "$OUT" <<'PY'
import json, sys, os
out = sys.argv[1]
rec = json.load(open(os.path.join(out, "recordings.json")))
cap = json.load(open("sim-fixtures/torso-01/capture.json"))
bfc = {c["name"]: c["base_from_color"] for c in cap["cameras"]}
lines = ["[daemon]", "max_camera_skew_ms = 200.0", ""]
for c in rec["cameras"]:
    lines += ["[[cameras]]", f'name = "{c["name"]}"', f'serial = "{c["serial"]}"',
              f'playback = "{os.path.join(out, c["file"])}"', "loop_playback = true",
              "settle_frames = 5", f"base_from_color = {json.dumps(bfc[c['name']])}", ""]
open(os.path.join(out, "cameras.toml"), "w").write("\n".join(lines))
PY
./target/release/pleura --config "$OUT/cameras.toml" bench-cameras --captures "${1:-30}"
