#!/usr/bin/env bash
# Build pleura's pose models and install ONNX Runtime, from registry
# packages only, into the model directory (outside the repository):
#   $PLEURA_MODEL_DIR, else ${XDG_CACHE_HOME:-~/.cache}/pleura/models
# - a Python venv beside it with the pinned converter stack and the
#   onnxruntime wheel (pleura loads its libonnxruntime.so.1.22.1);
# - BlazePose detector + full landmark model from PyPI mediapipe==0.10.14
#   (Apache-2.0; the wheel is only unpacked, never installed), the heavy
#   landmark model from npm @mediapipe/pose@0.5.1675469404 (Apache-2.0);
#   converted to ONNX with tf2onnx (opset 13);
# - the test graphs of scripts/build_models.py.
# Idempotent: does nothing when the directory was built by this exact
# script, requirements and builder. Weights are never committed.
set -euo pipefail
cd "$(dirname "$0")/.."

DIR="${PLEURA_MODEL_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/models}"
ROOT="$(dirname "$DIR")"
STAMP="$(cat scripts/setup_models.sh scripts/models-requirements.txt scripts/build_models.py | sha256sum | cut -c1-16)"
if [ -f "$DIR/manifest.json" ] && [ "$(cat "$DIR/.stamp" 2>/dev/null)" = "$STAMP" ]; then
  echo "setup_models: $DIR is up to date"
  exit 0
fi
mkdir -p "$ROOT/downloads"
VENV="$ROOT/venv"
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/pip" install -q --disable-pip-version-check -r scripts/models-requirements.txt
if ! ls "$ROOT"/downloads/mediapipe-0.10.14-*.whl >/dev/null 2>&1; then
  "$VENV/bin/pip" download -q --disable-pip-version-check --no-deps mediapipe==0.10.14 -d "$ROOT/downloads"
fi
WHEEL="$(ls "$ROOT"/downloads/mediapipe-0.10.14-*.whl | head -1)"
TGZ="$ROOT/downloads/mediapipe-pose-0.5.1675469404.tgz"
if [ ! -f "$TGZ" ]; then
  (cd "$ROOT/downloads" && npm pack -q @mediapipe/pose@0.5.1675469404 >/dev/null)
fi
rm -rf "$DIR.tmp"
TF_CPP_MIN_LOG_LEVEL=3 "$VENV/bin/python" scripts/build_models.py "$DIR.tmp" "$WHEEL" "$TGZ" 2> "$ROOT/build_models.log" \
  || { cat "$ROOT/build_models.log" >&2; exit 1; }
rm -rf "$DIR.tmp/work"
rm -rf "$DIR"
mv "$DIR.tmp" "$DIR"
# The manifest names the library inside the venv, which stays where it is.
echo "$STAMP" > "$DIR/.stamp"
echo "setup_models: models and ONNX Runtime ready in $DIR"
