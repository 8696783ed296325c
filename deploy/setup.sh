#!/usr/bin/env bash
# Create .venv and install tandem with its test tools. Safe to run again; a fresh machine needs
# only Python 3.10+ (3.11 takes the CPU build of torch 2.13.0 that lies on this project's disks).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
# torch first and pinned where it can be: 2.13.0 is the CPU build found locally; elsewhere any
# torch >= 2.13 the index offers (a CUDA build on a GPU machine).
if ! python -c "import torch" 2>/dev/null; then
  python -m pip install --quiet "torch==2.13.0" || python -m pip install --quiet "torch>=2.13.0"
fi
python -m pip install --quiet -e '.[test]'
# Network namespaces for the multi-host test need iproute2's `ip`.
if ! command -v ip >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  (apt-get update -qq && apt-get install -y -qq iproute2) >/dev/null 2>&1 || echo "note: could not install iproute2; the multi-host test will be skipped"
fi
echo "tandem installed in $(pwd)/.venv ($(python -c 'import torch; print("torch", torch.__version__)'))"
