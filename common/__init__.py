"""tandem's domain code, in rooms layered bottom to top; a room imports only rooms below it.

    cli/          `tandem ...` / `python -m common.cli SERVICE`: the front door, may import any room
    bench/        micro-benchmarks (`tandem bench ...`); import any room below
    robot/        `tandem robot`: the driver protocol's runner (eval's loop against a driver) and drivers
    training/     PPO, discriminator training, the learners, the actor's algorithm, in-process mode
    evaluation/   `tandem eval` paired trials and their records, the trial options, the all-in-one
                  baseline, calibration, figures
    agents/       explorers and discriminators (CNN, ICP, Bayes) as policies over grids
    nets/         torch networks, their numpy incremental form, checkpoints
    replay/       the replay tables (grids, segments) and their parts: store, queue, limiter, journal
    transport/    Zenoh: keys, the generic codec, the messages, sessions and pub/sub, the replay client,
                  schedule, versions, certs
    sim/          the grid encoding, objects, the PyBullet finger world, the gymnasium env
    config/       every setting, imported by every room; imports none of them, only registry.py
    registry.py   the names of explorers, discriminators and architectures, declared once, each with
                  the entry point ("module:attribute") that builds it; imports no room
    topology.py   every service, declared once: its module, help, role and grants, launch and metrics
                  record; imports no room
    files.py      whole-file atomic writes (checkpoints, snapshots, state files); imports no room
    threads.py    one torch and one BLAS thread per process; imports no room

Siblings, listed one above the other, do not import each other: training and evaluation, nets and
replay, nets and transport. Robot sits on evaluation (its records, trial seeds and options),
agents, sim and transport. Replay sits on transport's message types (`messages`), whose records its
stores take and give, and on nothing else of it. Within a room no modules import each other in a
circle: what two of them share lives below both (`common.sim.grid.grid_batch_view` for the
agents, `common.evaluation.records` for the trial loops).

`services/` and `deploy/` sit above all of `common`, and `deploy/` above `services/`. Nothing in
`common` imports them but the CLI, which starts them, and nothing imports the CLI: what it shares
with `tandem robot` lives in `common.evaluation.options`. A benchmark of a service lives beside it
(`services/actor/bench.py`, `services/buffer/journal_bench.py`, `deploy/oversize.py`).

Imports are absolute (`from common.sim.grid import GRID_SHAPE`), never relative. An import made
inside a function keeps a heavy library (torch, PyBullet, trimesh, zenoh) out of the modules that
do not need it, and says so; it never hides a circle. `.importlinter`, at the repository root,
holds these rules as import-linter contracts, which count imports inside functions as well, and
`tests/test_layers.py` runs `lint-imports` with the tests.

Importing `common` registers the gymnasium environment `tandem/FloatingFinger-v0`. The entry point
is a string so that importing `common` stays cheap (no PyBullet, no torch); `common/registry.py`
names what builds each explorer, discriminator and architecture the same way, for the same reason,
and imports it only when it is first built.
"""

import gymnasium

ENV_ID = "tandem/FloatingFinger-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="common.sim.env:FloatingFingerEnv")
