#!/usr/bin/env bash
# Set up ArborSplat-TI on a fresh machine: the system library open3d needs, and .venv/ in the
# repository root with the project, its test dependencies and the perception and cluster extras. Safe to run
# again (it only adds what is missing).
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d links against libusb-1.0 (a Debian/Ubuntu package on a bare machine).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing libusb-1.0 (needed by open3d)"
    SUDO=""
    if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libusb-1.0-0
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $($PYTHON --version)"
    "$PYTHON" -m venv .venv
fi
# torch first, pinned to the CPU wheel this machine carries; a later range it satisfies then
# installs nothing more (an unpinned torch would pull a multi-GB CUDA build).
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/pip install -q --upgrade pip
    .venv/bin/pip install -q "torch==2.13.0"
fi
# perception: transformers for the SAM 3 / Depth Anything adapters, which tests/test_perception.py
# runs with tiny random models; cluster: Ray, for the study test of tests/test_experiments.py.
if ! .venv/bin/python -c "import arborsplat_ti, taichi, open3d, kiss_icp, pytest, xdist, transformers, ray" 2>/dev/null \
   || [ pyproject.toml -nt .venv/.arborsplat-installed ]; then
    .venv/bin/pip install -q -e '.[test,perception,cluster]'
    touch .venv/.arborsplat-installed
fi
echo "setup: ready ($(.venv/bin/python -c 'import taichi, torch; print("taichi", taichi.__version__, "torch", torch.__version__)' 2>/dev/null | tail -1))"
