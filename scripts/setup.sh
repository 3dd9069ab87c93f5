#!/usr/bin/env bash
# Set up geosem on a fresh machine: system EGL libraries (headless MuJoCo rendering), a virtual
# environment in .venv, torch, and the project with its test extras. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
# The tested versions of every package (scripts/constraints.txt); CONSTRAINTS= (empty) resolves the
# newest versions that pyproject.toml allows instead (`make test-latest`).
CONSTRAINTS=${CONSTRAINTS-scripts/constraints.txt}
pin=()
[ -n "$CONSTRAINTS" ] && pin=(-c "$CONSTRAINTS")

# MuJoCo renders headless through EGL (Mesa on a CPU machine). Install the libraries if missing.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        echo "installing Mesa EGL libraries (apt-get)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 >/dev/null
    else
        echo "warning: libEGL / Mesa drivers not found; install libegl1 libegl-mesa0 libgl1-mesa-dri" >&2
    fi
fi

if [ -z "$CONSTRAINTS" ]; then
    upgrade=(--upgrade --upgrade-strategy eager)
else
    upgrade=()
fi
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# torch first, pinned: the CPU build of 2.13.0. A GPU user installs a CUDA build of torch 2.13.0
# into the venv before running this script; an installed torch 2.13.0 is kept as it is.
if ! "$VENV/bin/python" -c 'import torch, sys; sys.exit(0 if torch.__version__.startswith("2.13.0") else 1)' 2>/dev/null; then
    "$VENV/bin/python" -m pip install -q torch==2.13.0
fi
"$VENV/bin/python" -m pip install -q "${pin[@]}" "${upgrade[@]}" -e '.[test]'
# robomimic's own dataset code reads our files in tests/test_robomimic.py. Without its
# dependencies: they would replace torch 2.13.0 (pip resolves torchvision and a newer torch).
"$VENV/bin/python" -m pip install -q --no-deps 'robomimic==0.3.0'
echo "geosem is set up in $VENV (activate with: source $VENV/bin/activate)"
