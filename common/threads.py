"""One compute thread per process: torch's intra-op pool and numpy's BLAS pool alike.

tandem runs one process per core (an actor, two learners, the buffer; `tandem eval`'s workers),
so a process's own thread pool only oversubscribes the cores. Torch's is limited by
`torch.set_num_threads`; numpy's OpenBLAS keeps a pool of its own, one thread per core, that
torch's setting does not touch. On this project's 2-core machines, with the other core busy, a
(48, 128) x (128, 128) product took 1.7 ms with two BLAS threads against 0.05 ms with one, and the
actor's numpy evaluators (common.nets.incremental) are made of such products. Imports no room.
"""

from __future__ import annotations


def limit_compute_threads(threads: int = 1) -> None:
    """Run torch and numpy's BLAS on `threads` threads in this process (0: leave both as they are)."""
    if isinstance(threads, bool) or int(threads) != threads or threads < 0:
        raise ValueError(f"threads must be a whole number >= 0 (0: the libraries' defaults), got {threads!r}")
    if threads == 0:
        return
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(int(threads))
    # Process-wide and for good: the limit object is not used as a context manager on purpose.
    threadpool_limits(limits=int(threads), user_api="blas")
