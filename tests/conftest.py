"""Suite-wide settings.

One torch thread per test process: on a 2-core machine that also runs routers and service
processes, torch's default of one thread per core makes every small forward pass wait for a
busy core (a 1 MFLOP net went from 4 ms to 90 ms under load).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
