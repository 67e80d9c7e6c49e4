#!/usr/bin/env bash
# Build pleura's pose models and install ONNX Runtime, from registry
# packages only, outside the repository:
#   models:  $PLEURA_MODEL_DIR, else ${XDG_CACHE_HOME:-~/.cache}/pleura/models
#   runtime: <that>/../onnxruntime-1.22.1 (PyPI onnxruntime wheel, unpacked:
#            pleura loads its libonnxruntime.so.1.22.1)
# - BlazePose heavy landmark model from npm @mediapipe/pose@0.5.1675469404,
#   full landmark model from PyPI mediapipe==0.10.14 (both Apache-2.0; the
#   wheel is only unpacked, never installed), converted to ONNX by tf2onnx
#   (opset 13) in a throw-away venv (scripts/models-requirements.txt);
# - the test graphs of scripts/build_models.py.
# Idempotent: does nothing when the directory was built by this exact
# script, requirements and builder. Weights are never committed.
set -euo pipefail
cd "$(dirname "$0")/.."

ORT_VERSION=1.22.1
DIR="${PLEURA_MODEL_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/models}"
ROOT="$(dirname "$DIR")"
STAMP="$(cat scripts/setup_models.sh scripts/models-requirements.txt scripts/build_models.py | sha256sum | cut -c1-16)"
ORT_LIB="$ROOT/onnxruntime-$ORT_VERSION/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION"
if [ -f "$DIR/manifest.json" ] && [ -f "$ORT_LIB" ] && [ "$(cat "$DIR/.stamp" 2>/dev/null)" = "$STAMP" ]; then
  echo "setup_models: $DIR is up to date"
  exit 0
fi
mkdir -p "$ROOT/downloads"
# One throw-away venv does all the pip work (Debian's python3 has no pip of
# its own and refuses system-wide installs).
VENV="$ROOT/convert-venv"
rm -rf "$VENV" "$DIR.tmp"
python3 -m venv "$VENV"
PIP=("$VENV/bin/pip" --disable-pip-version-check -q)
if [ ! -f "$ORT_LIB" ]; then
  rm -rf "$ROOT/onnxruntime-$ORT_VERSION"
  "${PIP[@]}" install --no-deps --target "$ROOT/onnxruntime-$ORT_VERSION" "onnxruntime==$ORT_VERSION"
fi
if ! ls "$ROOT"/downloads/mediapipe-0.10.14-*.whl >/dev/null 2>&1; then
  "${PIP[@]}" download --no-deps mediapipe==0.10.14 -d "$ROOT/downloads"
fi
WHEEL="$(ls "$ROOT"/downloads/mediapipe-0.10.14-*.whl | head -1)"
TGZ="$ROOT/downloads/mediapipe-pose-0.5.1675469404.tgz"
if [ ! -f "$TGZ" ]; then
  (cd "$ROOT/downloads" && npm pack -q @mediapipe/pose@0.5.1675469404 >/dev/null)
fi
"${PIP[@]}" install -r scripts/models-requirements.txt
TF_CPP_MIN_LOG_LEVEL=3 "$VENV/bin/python" scripts/build_models.py "$DIR.tmp" "$WHEEL" "$TGZ" "$ORT_LIB" "$ORT_VERSION" \
  2> "$ROOT/build_models.log" || { cat "$ROOT/build_models.log" >&2; exit 1; }
rm -rf "$DIR.tmp/work" "$DIR" "$VENV"
mv "$DIR.tmp" "$DIR"
echo "$STAMP" > "$DIR/.stamp"
echo "setup_models: models in $DIR, ONNX Runtime $ORT_VERSION at $ORT_LIB"
