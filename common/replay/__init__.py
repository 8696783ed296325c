"""The buffer's data structures, independent of transport: the compact grid store and its
snapshots, the explorer's segment queue, the sample-to-insert rate limiter, and the append-only
journal replayed after a crash.

May import: `common.config`, `common.sim` (the grid encoding) and modules of this room.
"""
