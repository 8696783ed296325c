"""tandem's domain code, in rooms layered bottom to top; a room imports only rooms below it.

    cli.py        `tandem ...` / `python -m common.cli SERVICE`: the front door, may import any room
    bench/        micro-benchmarks (`tandem bench ...`); import any room below
    robot/        `tandem robot`: the driver protocol's runner (eval's loop against a driver) and drivers
    training/     PPO, discriminator training, the learners, the actor's algorithm, in-process mode
    evaluation/   `tandem eval` paired trials, the all-in-one baseline, calibration, figures
    agents/       explorers and discriminators (CNN, ICP, Bayes) as policies over grids
    nets/         torch networks, their numpy incremental form, checkpoints
    replay/       the buffer's stores: grid store, segment queue, rate limiter, journal
    transport/    Zenoh: message schemas and keys (wire), sessions and pub/sub, schedule, versions, certs
    sim/          the grid encoding, objects, the PyBullet finger world, the gymnasium env
    config.py     every setting, imported by every room; imports none of them, only registry.py
    registry.py   the names of explorers, discriminators and architectures, declared once; imports no room
    files.py      whole-file atomic writes (checkpoints, snapshots, state files); imports no room
    threads.py    one torch and one BLAS thread per process; imports no room

Rooms on one line of the list may not import each other unless one is listed below the other:
training and evaluation are siblings (neither imports the other), and so is nets to replay and
to transport. Robot sits on evaluation (its records and trial seeds), agents, sim and transport. Replay sits on transport's message types (`wire`), whose records its stores take
and give, and on nothing else of it. `services/` and `deploy/` sit above all of
`common`. Imports are absolute (`from common.sim.grid import GRID_SHAPE`), never relative.

Importing `common` registers the gymnasium environment `tandem/FloatingFinger-v0`. The entry point
is a string so that importing `common` stays cheap (no PyBullet, no torch).
"""

import gymnasium

ENV_ID = "tandem/FloatingFinger-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="common.sim.env:FloatingFingerEnv")
