#!/usr/bin/env bash
# Build the Debian package of the bedside service from this checkout:
# target/debian/pleura_<version>-1_amd64.deb (cargo-deb, configured in
# Cargo.toml's [package.metadata.deb]).
#
# Everything the service needs lands under /usr/lib/pleura, readable by the
# unprivileged `pleura` user with ProtectHome=yes (nothing points back into
# the builder's home or checkout):
#   /usr/bin/pleura                      RUNPATH /usr/lib/pleura/lib
#   /usr/lib/pleura/lib/                 librealsense (PyPI's pyrealsense2 wheel)
#   /usr/lib/pleura/ur-venv/             ur_rtde's site-packages (PyPI wheel)
#   /usr/lib/pleura/models/              the pose models, ONNX Runtime, manifest
#   /etc/pleura/pleura.toml              the site configuration (a conffile)
#   /usr/share/pleura/replay/torso-01/   the replay capture the default runs
#   the unit, sysusers, tmpfiles and udev rules; the docs.
# Needs what scripts/setup.sh builds (the release binary with
# --features ur-rtde,realsense, the venvs, the models) and patchelf.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
cache=${XDG_CACHE_HOME:-$HOME/.cache}/pleura
stage=target/package/root
CARGO_DEB_VERSION=3.8.0

command -v patchelf >/dev/null || { echo "package: patchelf is missing (Debian: apt install patchelf)" >&2; exit 1; }
tools=$cache/tools
if [ "$("$tools/bin/cargo-deb" --version 2>/dev/null | awk '{print $2}')" != "$CARGO_DEB_VERSION" ]; then
  cargo install --quiet --locked --root "$tools" cargo-deb --version "$CARGO_DEB_VERSION"
fi

export PKG_CONFIG_PATH="$root/.sdk/realsense2/lib/pkgconfig${PKG_CONFIG_PATH:+:$PKG_CONFIG_PATH}"
cargo build --release --locked --features ur-rtde,realsense
bin=target/release/pleura

rm -rf target/package
install -d "$stage"/usr/bin "$stage"/usr/lib/pleura/lib "$stage"/usr/lib/pleura/models/onnxruntime \
  "$stage"/usr/lib/pleura/ur-venv/lib/python3.11 "$stage"/etc/pleura "$stage"/usr/share/pleura/replay \
  "$stage"/usr/share/pleura/examples "$stage"/usr/share/doc/pleura

# The binary: stripped, then its RUNPATH pointed at the package's lib dir.
install -m 0755 "$bin" "$stage/usr/bin/pleura"
strip --strip-debug "$stage/usr/bin/pleura"
patchelf --set-rpath /usr/lib/pleura/lib "$stage/usr/bin/pleura"

# librealsense: every library the binary needs from the set-up's lib dir,
# the file itself (the set-up's are symlinks into its venv).
rslib=$(pkg-config --variable=libdir realsense2)
for need in $(readelf -d "$bin" | sed -n 's/.*(NEEDED).*\[\(.*\)\]/\1/p'); do
  if [ -e "$rslib/$need" ]; then install -m 0644 "$(readlink -f "$rslib/$need")" "$stage/usr/lib/pleura/lib/$need"; fi
done
[ -n "$(ls "$stage/usr/lib/pleura/lib")" ] || { echo "package: no librealsense found in $rslib" >&2; exit 1; }

# ur_rtde: its wheel's files only (no pip, no setuptools).
site=$cache/ur-venv/lib/python3.11/site-packages
[ -d "$site" ] || { echo "package: $site is missing (scripts/setup_ur.sh)" >&2; exit 1; }
install -d "$stage/usr/lib/pleura/ur-venv/lib/python3.11/site-packages"
( cd "$site" && ls -d ./*rtde* ./*dashboard_client* ./*script_client* ./urcl ur_rtde-*.dist-info ) |
  while read -r f; do cp -a "$site/$f" "$stage/usr/lib/pleura/ur-venv/lib/python3.11/site-packages/"; done

# The pose models and ONNX Runtime, with a manifest naming the library
# relative to itself (the test-only models stay out).
models=$cache/models
python3 - "$models" "$stage/usr/lib/pleura/models" <<'PY'
import json, os, shutil, sys
src, dst = sys.argv[1], sys.argv[2]
m = json.load(open(os.path.join(src, "manifest.json")))
lib = m["onnxruntime_library"]
libdir = os.path.dirname(lib)
for f in os.listdir(libdir):
    if f.startswith("libonnxruntime"):
        shutil.copy2(os.path.join(libdir, f), os.path.join(dst, "onnxruntime", f))
m["onnxruntime_library"] = "onnxruntime/" + os.path.basename(lib)
m["models"] = {k: v for k, v in m["models"].items() if not k.startswith("test/")}
for k in m["models"]:
    shutil.copy2(os.path.join(src, k), os.path.join(dst, k))
m["packaged"] = "scripts/package.sh"
json.dump(m, open(os.path.join(dst, "manifest.json"), "w"), indent=2)
PY

# The site configuration: the shipped defaults with the installed paths.
conf=$stage/etc/pleura/pleura.toml
{
  echo "# pleura's site configuration (installed by the pleura package; a conffile:"
  echo "# your edits survive upgrades). The defaults run the replay cell: the"
  echo "# packaged capture for both cameras, the in-process arm simulator."
  echo "# Commissioning: docs/calibration.md and docs/cameras.md in /usr/share/doc/pleura."
  sed -e 's|^replay_front = "sim-fixtures/torso-01"|replay_front = "/usr/share/pleura/replay/torso-01"|' \
      -e 's|^model_dir = ""|model_dir = "/usr/lib/pleura/models"|' \
      -e 's|^venv = ""  |venv = "/usr/lib/pleura/ur-venv"|' config/pleura.toml
} >"$conf"
for want in 'replay_front = "/usr/share/pleura/replay/torso-01"' 'model_dir = "/usr/lib/pleura/models"' 'venv = "/usr/lib/pleura/ur-venv"'; do
  grep -qF "$want" "$conf" || { echo "package: config/pleura.toml changed; $want not written" >&2; exit 1; }
done

cp -a sim-fixtures/torso-01 "$stage/usr/share/pleura/replay/"
install -m 0644 config/pleura.toml config/replay.toml "$stage/usr/share/pleura/examples/"
install -m 0644 README.md ARCHITECTURE.md docs/*.md "$stage/usr/share/doc/pleura/"

cargo_deb() { "$tools/bin/cargo-deb" "$@"; }
cargo_deb --no-build --no-strip --fast --locked -p pleura
ls target/debian/pleura_*.deb
