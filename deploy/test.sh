#!/usr/bin/env bash
# Set up and run the whole test suite: real Zenoh routers, real PyBullet, real service processes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
. .venv/bin/activate
export OMP_NUM_THREADS=1
python -m pytest -q --durations=25 "$@"
