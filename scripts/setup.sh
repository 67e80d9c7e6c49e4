#!/usr/bin/env bash
# Set up pleura on a fresh Debian 12 machine and run the main job: localize
# the project's own replay capture (writing the operator's pictures), then
# the daemon on config/replay.toml through one full cycle driven by
# `pleura ctl` (localize -> move T1 -> contact -> hold -> retract).
# Installs nothing that is not on the package registries: the C toolchain,
# Python's venv and npm from Debian, the Rust crates from crates.io, the
# pose models' sources and ONNX Runtime from PyPI and npm
# (scripts/setup_models.sh), librealsense from PyPI (scripts/setup_realsense.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v cc >/dev/null 2>&1 || need_apt+=(gcc libc6-dev)
command -v pkg-config >/dev/null 2>&1 || need_apt+=(pkg-config)
command -v python3 >/dev/null 2>&1 || need_apt+=(python3)
python3 -c 'import ensurepip, venv' >/dev/null 2>&1 || need_apt+=(python3-venv)
command -v npm >/dev/null 2>&1 || need_apt+=(npm)
# The tests check the systemd unit with systemd-analyze.
command -v systemd-analyze >/dev/null 2>&1 || need_apt+=(systemd)
# The operator's page is tested in a real browser: Debian's chromium,
# driven through chromedriver (tests/daemon.rs).
command -v chromium >/dev/null 2>&1 || need_apt+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need_apt+=(chromium-driver)
# The Debian package (scripts/package.sh) points the binary's RUNPATH at
# its own lib directory with patchelf.
command -v patchelf >/dev/null 2>&1 || need_apt+=(patchelf)
# The ur_rtde driver embeds CPython (pyo3): it links the interpreter's
# shared library (Debian: python3-dev).
python3 - <<'PY' >/dev/null 2>&1 || need_apt+=(python3-dev)
import os, sysconfig
lib = os.path.join(sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("LDLIBRARY"))
assert os.path.exists(lib) and lib.endswith(".so"), lib
PY
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq "${need_apt[@]}"
  else sudo apt-get update -qq && sudo apt-get install -y -qq "${need_apt[@]}"; fi
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found. pleura needs Rust >= 1.89 (Debian 12's packaged rustc is too old);" >&2
  echo "setup: install a toolchain with rustup, then run this script again." >&2
  exit 1
fi
./scripts/setup_models.sh
./scripts/setup_ur.sh
# librealsense 2.56.5 (PyPI's pyrealsense2) for the RealSense driver and its
# playback tests (docs/cameras.md).
./scripts/setup_realsense.sh
# OpenCV from PyPI: the tests cross-check the hand-eye solvers against it.
./scripts/setup_opencv.sh
# Open3D 0.19 from PyPI: the reference's fusion, run beside paper mode to
# compare the clouds point by point (tests/reference_fidelity.rs).
./scripts/setup_open3d.sh
# With the ur_rtde driver: the main job drives the fake controller through
# it; with the RealSense driver: `pleura cameras`, `pleura capture` and
# [[cameras]] work from this binary.
cargo build --release --locked --features ur-rtde,realsense
./target/release/pleura --config config/pleura.toml localize sim-fixtures/torso-01 --overlay target/overlay
# The main job: the daemon on the replay cell through one full cycle.
./scripts/replay_cycle.sh
# The bedside package (docs/install.md): target/debian/pleura_*.deb, which
# the tests install and run as the pleura user under CI (tests/package.rs).
./scripts/package.sh
