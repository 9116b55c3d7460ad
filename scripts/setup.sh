#!/usr/bin/env bash
# Set up ecsv-recon on a fresh Debian/Ubuntu machine: system library, venv, CPU torch, the project.
# Idempotent: rerunning only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
    # open3d's import needs libusb-1.0
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ] && ! "$PY" -m venv --help >/dev/null 2>&1; then
    echo "setup: $PY has no venv module (Debian/Ubuntu: apt-get install python3-venv)" >&2; exit 1
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch first, pinned: a CPU build where pip finds one (this project's machines keep a 2.13.0 CPU
# wheel on disk). Elsewhere PyPI's Linux wheels are CUDA builds of several GB: set
# TORCH_INDEX=https://download.pytorch.org/whl/cpu to take PyTorch's CPU index instead.
.venv/bin/python -c "import torch" 2>/dev/null ||
    .venv/bin/pip install -q torch==2.13.0 ${TORCH_INDEX:+--index-url "$TORCH_INDEX"}
.venv/bin/pip install -q -e '.[test]'
