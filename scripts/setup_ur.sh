#!/usr/bin/env bash
# Install the real ur_rtde library (PyPI ur_rtde==1.6.5, a cp311 manylinux
# wheel with no Python dependencies) into a venv outside the repository:
#   ${XDG_CACHE_HOME:-~/.cache}/pleura/ur-venv   (or $PLEURA_UR_VENV)
# The tests drive it against pleura's fake UR controller. Idempotent.
set -euo pipefail
VENV="${PLEURA_UR_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/ur-venv}"
if "$VENV/bin/python" -c 'import rtde_control, rtde_receive, dashboard_client' >/dev/null 2>&1; then
  echo "setup_ur: $VENV is up to date"
  exit 0
fi
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check --no-deps ur_rtde==1.6.5
"$VENV/bin/python" -c 'import rtde_control, rtde_receive, dashboard_client'
echo "setup_ur: ur_rtde 1.6.5 in $VENV"
