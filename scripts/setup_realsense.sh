#!/usr/bin/env bash
# Make librealsense 2.56.5 available to the `realsense` cargo feature on a
# machine without a librealsense package (Debian 12 has none):
#   1. Debian's libusb-1.0-0 (librealsense's USB backend needs it);
#   2. PyPI's pyrealsense2==2.56.5.9235 (with numpy and pillow) in a venv outside the repository,
#      ${XDG_CACHE_HOME:-~/.cache}/pleura/rs-venv (or $PLEURA_RS_VENV): its
#      extension module has librealsense 2.56.5 linked in and exports the
#      rs2_* C API, the same release realsense-sys 2.56.5 (realsense-rust
#      1.3) was generated from, so its shipped bindings match the ABI;
#   3. .sdk/realsense2/ in the checkout (git-ignored): lib/ with the module
#      symlinked as librealsense2.so and under its SONAME, and
#      lib/pkgconfig/realsense2.pc, which .cargo/config.toml puts on
#      PKG_CONFIG_PATH (unless you set PKG_CONFIG_PATH yourself). The module
#      leaves the Python C API undefined, so the .pc asks (pleura_needs_python)
#      for libpython3.11 to be linked; drivers/camera/build.rs reads it.
# The recordings the tests play are made with the same venv's pyrealsense2
# (scripts/make_recordings.py). Idempotent. A machine with a real
# librealsense 2.56 install needs none of this: set PKG_CONFIG_PATH to it.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${PLEURA_RS_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/pleura/rs-venv}"
SDK="$PWD/.sdk/realsense2"
WANT=2.56.5.9235

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq libusb-1.0-0
  else sudo apt-get update -qq && sudo apt-get install -y -qq libusb-1.0-0; fi
fi
# numpy and pillow: scripts/make_recordings.py reads the capture's PNGs.
if ! "$VENV/bin/python" -c "import pyrealsense2, numpy, PIL, importlib.metadata as m; assert m.version('pyrealsense2') == '$WANT'" >/dev/null 2>&1; then
  rm -rf "$VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "pyrealsense2==$WANT" numpy==2.4.6 pillow==13.0.0
fi
MOD=$("$VENV/bin/python" - <<'PY'
import glob, os, pyrealsense2
d = os.path.dirname(pyrealsense2.__file__)
(m,) = glob.glob(os.path.join(d, "pyrealsense2.cpython-*.so"))
print(m)
PY
)
SONAME=$(python3 - "$MOD" <<'PY'
# The ELF's DT_SONAME, read without binutils.
import struct, sys
f = open(sys.argv[1], "rb").read()
assert f[:4] == b"\x7fELF" and f[4] == 2, "not a 64-bit ELF"
shoff, = struct.unpack_from("<Q", f, 0x28)
shentsize, shnum = struct.unpack_from("<HH", f, 0x3A)
secs = [struct.unpack_from("<IIQQQQIIQQ", f, shoff + i * shentsize) for i in range(shnum)]
dyn = next(s for s in secs if s[1] == 6)          # SHT_DYNAMIC
strtab = secs[dyn[6]]                              # sh_link -> .dynstr
for i in range(0, dyn[5], 16):
    tag, val = struct.unpack_from("<qQ", f, dyn[4] + i)
    if tag == 14:                                  # DT_SONAME
        s = f[strtab[4] + val:]
        print(s[:s.index(b"\0")].decode()); break
PY
)
PYLIBDIR=$(python3 -c 'import sysconfig; print(sysconfig.get_config_var("LIBDIR"))')
mkdir -p "$SDK/lib/pkgconfig"
ln -sfn "$MOD" "$SDK/lib/librealsense2.so"
ln -sfn "$MOD" "$SDK/lib/$SONAME"
cat > "$SDK/lib/pkgconfig/realsense2.pc" <<PC
prefix=$SDK
libdir=\${prefix}/lib
pleura_needs_python=python3.11
pleura_python_libdir=$PYLIBDIR

Name: realsense2
Description: librealsense $WANT as linked into PyPI pyrealsense2 (scripts/setup_realsense.sh)
Version: 2.56.5
Libs: -L\${libdir} -lrealsense2
Cflags:
PC
echo "setup_realsense: librealsense from pyrealsense2 $WANT ($VENV) as $SDK/lib/librealsense2.so"
