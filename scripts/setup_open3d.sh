#!/usr/bin/env bash
# Open3D 0.19 (the reference's version) from PyPI in a venv outside the
# repository, ${XDG_CACHE_HOME:-~/.cache}/pleura/o3d19-venv (or
# $PLEURA_O3D_VENV): tests/reference_fidelity.rs fuses the real capture
# with it, as the reference does (scripts/open3d_cloud.py), and compares
# paper mode's down-sampled cloud with Open3D's point by point. Nothing in
# pleura links Open3D. Its wheel and dependencies are large (≈ 1.8 GB
# installed), pinned in scripts/open3d-requirements.txt. Idempotent.
set -euo pipefail
VENV="${PLEURA_O3D_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/o3d19-venv}"
if "$VENV/bin/python" -c 'import open3d; assert open3d.__version__ == "0.19.0"' >/dev/null 2>&1; then
  echo "setup_open3d: $VENV is up to date"
  exit 0
fi
rm -rf "$VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q --disable-pip-version-check -r "$(dirname "$0")/open3d-requirements.txt"
"$VENV/bin/python" -c 'import open3d; assert open3d.__version__ == "0.19.0"'
echo "setup_open3d: Open3D 0.19.0 in $VENV"
