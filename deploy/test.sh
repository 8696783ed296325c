#!/usr/bin/env bash
# Set up and run the whole test suite: real Zenoh routers, real PyBullet, real service processes.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
. .venv/bin/activate
export OMP_NUM_THREADS=1
# Two workers, each given whole test files (their routers and fixtures are per file), when the
# cores are free: most tests wait on real processes and a router (the robot tests alone kept the
# two cores 43% busy), so two workers take about a third off on a quiet machine
# (docs/reliability.md has the runs). On a busy one they only add load: beside a smoke training run two
# workers failed two learner tests on their time limits, which pass in one process. So it runs in
# one process when the last minute's load average is already at the core count.
# TANDEM_TEST_WORKERS=N chooses (0: this one process).
workers=${TANDEM_TEST_WORKERS:-$(python -c 'import os; print(2 if os.getloadavg()[0] < (os.cpu_count() or 1) else 0)')}
echo "test.sh: $workers pytest-xdist workers (0: one process); load average $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null)"
python -m pytest -q --durations=25 -n "$workers" --dist loadfile "$@"
