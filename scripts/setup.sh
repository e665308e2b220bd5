#!/usr/bin/env bash
# Set up mi_flexicubes in ./.venv on a fresh machine (Debian 12, Python >= 3.11).
#
#   bash scripts/setup.sh          # runtime dependencies
#   bash scripts/setup.sh --test   # plus the test dependencies and the viewer's (viser)
#
# Dr.Jit's LLVM backend needs libLLVM >= 17 (14, 15 and 16 abort with
# "LLVM ERROR: Cannot select ... fminimum"). When none is found this script
# installs Debian's libllvm19 with apt-get, and stops with a clear message
# where it cannot.
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
if [ "${1:-}" = "--test" ]; then extras="[test,view]"; fi  # tests/test_view.py needs the viewer

say() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }

PY="${PYTHON:-python3}"
command -v "$PY" >/dev/null || die "no $PY on PATH; install Python >= 3.11 (Debian: apt-get install python3 python3-venv)"
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || die "Python >= 3.11 is required, $PY is $("$PY" -c 'import sys; print(sys.version.split()[0])')"

if [ ! -x .venv/bin/python ]; then
  say "creating .venv with $("$PY" --version)"
  "$PY" -m venv .venv || die "could not create a virtual environment (Debian: apt-get install python3-venv)"
fi
say "installing mi-flexicubes$extras and its dependencies"
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".$extras" \
  || die "pip could not install the dependencies (see the messages above)"

have_llvm() {
  .venv/bin/python - <<'PY'
import sys
from mi_flexicubes.variant import find_libllvm, MIN_LLVM
import os
p = os.environ.get("DRJIT_LIBLLVM_PATH")
sys.exit(0 if p or any(v >= MIN_LLVM[0] for v, _ in find_libllvm()) else 1)
PY
}

if ! have_llvm; then
  say "no libLLVM >= 17 found; installing libllvm19 with apt-get"
  SUDO=""
  if [ "$(id -u)" != 0 ]; then
    command -v sudo >/dev/null && SUDO="sudo" || die "libLLVM >= 17 is missing and this user cannot run apt-get: run 'apt-get install -y libllvm19' as root, or set DRJIT_LIBLLVM_PATH to a libLLVM >= 17"
  fi
  command -v apt-get >/dev/null || die "libLLVM >= 17 is missing and there is no apt-get here: install LLVM >= 17 with your package manager, or set DRJIT_LIBLLVM_PATH to its libLLVM shared library"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get install -y -q libllvm19 >/dev/null 2>&1 \
    || { $SUDO apt-get update -q >/dev/null 2>&1 && $SUDO apt-get install -y -q libllvm19 >/dev/null; } \
    || die "apt-get could not install libllvm19; install libLLVM >= 17 by hand or set DRJIT_LIBLLVM_PATH"
  have_llvm || die "libllvm19 was installed but no libLLVM >= 17 is visible to Dr.Jit; set DRJIT_LIBLLVM_PATH"
fi

.venv/bin/python -c '
import mi_flexicubes as mf
v = mf.select_variant("llvm_ad_rgb")
import drjit as dr, mitsuba as mi
x = dr.minimum(mi.Float([1, 2, 3]), 2.0)
assert x.numpy().tolist() == [1, 2, 2]
print("[setup] ok: %s on libLLVM %s" % (v, ".".join(map(str, mf.check_llvm()))))
' || die "Dr.Jit's LLVM backend does not run (see above)"
