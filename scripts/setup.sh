#!/usr/bin/env bash
# Set up decaysim on Debian 12 / Ubuntu as root: libLLVM 19 for Dr.Jit's LLVM backend, Python,
# and a virtual environment in .venv with the package installed (editable).
# Usage: scripts/setup.sh            # everything to run: the package with all its extras
#        scripts/setup.sh test       # and the test tools (pytest, iadpython, pygltflib, ruff)
set -euo pipefail
cd "$(dirname "$0")/.."
extra="${1:-}"

need_apt=()
have_llvm=""
for lib in /usr/lib/*/libLLVM-19.so* /usr/lib/llvm-19/lib/libLLVM*.so*; do
  [ -e "$lib" ] && have_llvm=1
done
[ -n "$have_llvm" ] || need_apt+=(libllvm19)
ldconfig -p 2>/dev/null | grep -q libatomic.so.1 || need_apt+=(libatomic1)
# OpenCV (ColorChecker detection in `decaysim compare`) links libGL and GLib.
ldconfig -p 2>/dev/null | grep -q libGL.so.1 || need_apt+=(libgl1)
ldconfig -p 2>/dev/null | grep -q libglib-2.0.so.0 || need_apt+=(libglib2.0-0)
command -v python3 >/dev/null || need_apt+=(python3)
python3 -c "import ensurepip, venv" >/dev/null 2>&1 || need_apt+=(python3-venv)
# The tests check the glTF exports with the Khronos glTF-Validator (a Node.js package).
if [ "$extra" = test ]; then
  command -v node >/dev/null || need_apt+=(nodejs)
  command -v npm >/dev/null || need_apt+=(npm)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: apt-get install ${need_apt[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# [all]: the optional features too ([compare] OpenCV ColorChecker detection and OpenImageIO,
# [usd] usd-core, [dask] dask.distributed, [bench] pyvista); [test] includes [all].
.venv/bin/python -m pip install -q -e ".[${extra:-all}]"
if [ "$extra" = test ] && [ ! -d .venv/gltf-validator/node_modules/gltf-validator ]; then
  npm install --silent --no-audit --no-fund --prefix .venv/gltf-validator \
    gltf-validator@2.0.0-dev.3.10
fi
echo "setup: done (.venv/bin/decaysim)"
