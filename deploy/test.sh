#!/usr/bin/env bash
# Set up and run the whole test suite: real Zenoh routers, real PyBullet, real service processes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
. .venv/bin/activate
export OMP_NUM_THREADS=1
# Two workers, each given whole test files (their routers and fixtures are per file): most tests
# wait on real processes and a router (the robot tests alone kept the two cores 43% busy), and
# two workers took the suite from 697 s to 445 s (docs/reliability.md). TANDEM_TEST_WORKERS=0
# runs it in this one process, as before.
python -m pytest -q --durations=25 -n "${TANDEM_TEST_WORKERS:-2}" --dist loadfile "$@"
