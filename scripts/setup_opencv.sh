#!/usr/bin/env bash
# OpenCV from PyPI (opencv-python-headless 4.10.0.84 with numpy) in a venv
# outside the repository, ${XDG_CACHE_HOME:-~/.cache}/pleura/cv-venv (or
# $PLEURA_CV_VENV): the tests cross-check pleura's own hand-eye solvers
# against OpenCV's calibrateHandEye (tests/calib_opencv.rs). Nothing in
# pleura links OpenCV. Idempotent.
set -euo pipefail
VENV="${PLEURA_CV_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/cv-venv}"
if "$VENV/bin/python" -c 'import cv2, numpy; assert cv2.__version__ == "4.10.0"; cv2.calibrateHandEye' >/dev/null 2>&1; then
  echo "setup_opencv: $VENV is up to date"
  exit 0
fi
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check numpy==2.4.6 opencv-python-headless==4.10.0.84
"$VENV/bin/python" -c 'import cv2; cv2.calibrateHandEye'
echo "setup_opencv: OpenCV 4.10.0 in $VENV"
